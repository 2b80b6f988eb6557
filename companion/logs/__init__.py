"""Logs: writing this project's MCAP logs and reading flight logs for replay.

- mcaplog.py         McapLog, the MCAP writer (mcap's own Writer, JSON-schema channels),
                     and read_messages/scan for this project's logs
- source.py          open_log: the format told by content, dispatched to FORMATS
- records.py         what every reader yields: Record, Damage, SourceStats, LogError
- mcap_source.py, tlog.py, ulog.py   one module per format; a new format is one module
                     (FORMAT, sniff, open_source) plus one entry in source.FORMATS
- mavlink_handler.py MAVLink messages of a log -> Records (shared by the tlog and MCAP readers)
"""
