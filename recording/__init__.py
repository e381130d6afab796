"""The log tooling: the MCAP writer and reader, the recorder process's loop, the report, the
replay, and the result files each process hands the launcher.
"""

__all__: list[str] = []
