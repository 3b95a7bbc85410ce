"""Resumable output, shared by ingest and export-tokens: what makes a long run safe to kill and to rerun.

    writer.py   ShardWriter (size-limited Arrow IPC shards: temp name + rename, hashed as written, fsynced),
                sha256_file, sync_files
    parts.py    part records (parts/<unit>.json, written once a unit's shards are in place), their
                fingerprints and the refusal of another run's output (read_part, check_other_parts)
    folder.py   output folder rules (new, empty or this kind's), its lock, stale temp cleanup
    units.py    units, --part K/N selection, and the one unit runner (run_units; Ray's twins in tritool.ray)

Frame shards' format, manifest and reader stay in tritool.data (schema.py, shards.py); token shards' in
tritool.tokens.
"""
