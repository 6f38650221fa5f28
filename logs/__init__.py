"""The sidecar's MCAP log format in one place: its layout, writer, reader, recovery, and the
reading of logs as episodes. The sidecar writes with it; the models, the simulator and the
``actprobe logs`` commands read with it.

- ``schema.py``: topics, encodings, the JSON schemas (the layout's one source);
- ``mcap_writer.py``: ``ChunkWriter``, a minimal MCAP writer fast on the per-message path;
- ``writer.py``: ``McapLog``, the rotating, periodically flushed log of one sidecar process;
- ``reader.py``: ``LogStream``/``iter_records``, a fast reader of finished or truncated files;
- ``files.py``: which files make a log (rotation order, folders, recovered copies);
- ``recover.py``: a truncated file rewritten into a finished one;
- ``summary.py``: per-file counts for ``actprobe logs ls``;
- ``episodes.py``: the logs read back as episodes (plain records, chunks in step order);
- ``errors.py``: ``LogError`` and its kinds;
- ``cli.py``: ``actprobe logs ls|recover``.

Layering: this package imports only ``actprobe.clients`` (the wire protocol's array codec and
outcomes), never ``actprobe.models`` or ``actprobe.sidecar``; nothing is imported here, so
``import actprobe.logs.cli`` works on a thin install without ``mcap``.
"""
