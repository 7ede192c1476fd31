"""The recorder: stores what travels on the bus in MCAP files, summarises, salvages and replays
them.

core.py is the log writer (pure: bytes and times in, files out), main.py the service around it,
logtools.py `info` and `salvage`, replay.py publishes a recording back onto the bus.
"""
