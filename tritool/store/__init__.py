"""Resumable output, shared by ingest and export-tokens: what makes a long run safe to kill and to rerun.

    writer.py   ShardWriter (size-limited Arrow IPC shards of the caller's schema: temp name + rename, hashed
                as written, fsynced), sha256_file, sync_files
    parts.py    part records (parts/<unit>.json, written once a unit's shards are in place), their
                fingerprints and the refusal of another run's output (read_part, check_other_parts)
    folder.py   output folder rules (new, empty or this kind's; files that can be created), its lock, stale
                temp cleanup

A leaf: it imports nothing of tritool but `atomic` and `errors`. The jobs that use it (tritool.jobs) hand in
what is theirs: the Arrow schema and row function of their shards, and how their fingerprint's options are
named in a refusal. Frame shards' format, manifest and reader are tritool.data's; token shards' tritool.tokens'.
"""
