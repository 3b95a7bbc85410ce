from tritool.cli.app import main

main()
