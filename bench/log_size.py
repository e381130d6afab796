"""Where a log's bytes go: its size by MCAP record type, per hour of the run, and how its chunks
would compress at other zstd levels.

Usage::

    python bench/log_size.py LOG.mcap [--json] [--levels 1,3,12]

Walks the file's records (opcode and length) and sums their sizes by type (chunks, message
indexes, chunk indexes, ...), scaled to an hour from the run's duration (the log's first and last
``log_time``). Then recompresses every chunk's records with zstd at each of ``--levels`` and
prints the ratio to the uncompressed size (the ``mcap`` writer uses zstandard's default, level 3).
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

__all__ = ["main", "record_sizes"]

_NAMES = {0x01: "header", 0x02: "footer", 0x03: "schema", 0x04: "channel", 0x05: "message", 0x06: "chunk",
          0x07: "message_index", 0x08: "chunk_index", 0x09: "attachment", 0x0A: "attachment_index",
          0x0B: "statistics", 0x0C: "metadata", 0x0D: "metadata_index", 0x0E: "summary_offset", 0x0F: "data_end"}


def record_sizes(path: Path) -> tuple[Counter, list[bytes], int, int]:
    """(bytes by record type, the chunks' decompressed records, first and last log_time [ns])."""
    import io

    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk

    from recording.logread import decompress_chunk

    sizes: Counter = Counter()
    chunks: list[bytes] = []
    t0 = t1 = 0
    with open(path, "rb") as f:
        f.read(8)
        while len(head := f.read(9)) == 9:
            op, ln = struct.unpack("<BQ", head)
            sizes[_NAMES.get(op, hex(op))] += 9 + ln
            if op == 0x06:
                c = Chunk.read(ReadDataStream(io.BytesIO(f.read(ln))))
                t0 = c.message_start_time if not t0 else min(t0, c.message_start_time)
                t1 = max(t1, c.message_end_time)
                chunks.append(decompress_chunk(c))
            else:
                f.seek(ln, 1)
    return sizes, chunks, t0, t1


def main(argv: list[str] | None = None) -> int:
    import zstandard

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--levels", default="1,3,12", help="zstd levels to recompress the chunks at")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    sizes, chunks, t0, t1 = record_sizes(args.log)
    run_s = max((t1 - t0) * 1e-9, 1e-9)
    total = args.log.stat().st_size
    raw = sum(len(c) for c in chunks)
    levels = {}
    for lvl in (int(v) for v in args.levels.split(",")):
        z = zstandard.ZstdCompressor(level=lvl)
        levels[lvl] = round(sum(len(z.compress(c)) for c in chunks) / raw, 3) if raw else None
    out = {"log": str(args.log), "bytes": total, "run_s": round(run_s, 3),
           "mb_per_hour": round(total / run_s * 3600 / 1e6),
           "by_record_mb_per_hour": {k: round(v / run_s * 3600 / 1e6) for k, v in sizes.most_common()},
           "chunk_records_uncompressed_bytes": raw, "zstd_ratio_by_level": levels}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{args.log}: {total / 1e6:.1f} MB over {run_s:.1f} s of log_time: {out['mb_per_hour']:,} MB per hour")
        for k, v in out["by_record_mb_per_hour"].items():
            print(f"  {k:<16} {v:>6,} MB per hour")
        print("  chunks recompressed with zstd: " + ", ".join(f"level {k} {v}" for k, v in levels.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
