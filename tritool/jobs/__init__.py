"""The resumable jobs and the runners of their units.

    ingest.py          a Source's units -> frame shards + part records -> manifest (tritool ingest, merge-manifests)
    export_tokens.py   a trained run + frame shards -> token shards + tokens_manifest.json (tritool export-tokens)
    units.py           units, --part K/N selection, run_unit, and the local runner (this process or a pool)
    ray_units.py       the same units as Ray tasks or on Ray actors (--engine ray)
    runner.py          the --engine local | ray switch: which runner a command gets

A job owns what is particular to its output (the frame or token schema, its fingerprint and how its options
are named in a refusal) and hands it to `tritool.store`, which knows nothing of frames, tokens or sources.
"""
