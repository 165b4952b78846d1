"""A minimal reproduction, outside the fleet, of the recorder's memory growth: the rerun SDK's
file sink keeps an index entry for every chunk written to a file until the file is closed.

    python -m bench.rerun_file_memory [--chunks 60000] [--rows 10] [--instances 1] [--part 0]

Only rerun and numpy: one recording saved to a file, `--chunks` chunks sent with
rr.send_columns (30 entities of Scalars, `--rows` rows of `--instances` values each), the
process's resident memory printed as it goes. The growth per chunk does not depend on the
chunk's size (rows x instances) and goes on as long as the file does; with `--part N` a new
file is started every N chunks (rr.save again), and the memory falls back each time (17 s).
Measured: docs/recording.md.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import rerun as rr

ENTITIES = 30


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chunks", type=int, default=60000)
    parser.add_argument("--rows", type=int, default=10)
    parser.add_argument("--instances", type=int, default=1)
    parser.add_argument("--part", type=int, default=0, help="a new file every this many chunks (0: one file)")
    args = parser.parse_args(argv)
    directory = tempfile.mkdtemp(prefix="rerun-file-memory-")
    rr.init("rerun-file-memory", recording_id="rerun-file-memory")
    rr.save(os.path.join(directory, "part0.rrd"))
    stream = rr.get_global_data_recording()
    flushes, t, base = args.chunks // ENTITIES, 0.0, None
    for f in range(flushes):
        times = t + np.arange(args.rows) * 0.1
        t = times[-1] + 0.1
        for e in range(ENTITIES):
            values = np.random.rand(args.rows * args.instances)
            rr.send_columns(f"e{e}", indexes=[rr.TimeColumn("t", duration=times)],
                            columns=rr.Scalars.columns(scalars=values).partition(np.full(args.rows, args.instances)))
        sent = (f + 1) * ENTITIES
        if args.part and sent % args.part < ENTITIES and base is not None:
            stream.flush()
            time.sleep(0.5)
            before = rss_mb()
            rr.save(os.path.join(directory, f"part{sent // args.part}.rrd"))  # the old file is closed
            time.sleep(1.0)
            print(f"{sent:6d} chunks: a new file: resident {before:7.1f} -> {rss_mb():7.1f} MB", flush=True)
        elif f == 9:
            stream.flush()
            time.sleep(0.5)
            base = rss_mb()
        elif base is not None and (f + 1) % max(1, flushes // 8) == 0:
            stream.flush()
            time.sleep(0.2)
            grown = rss_mb() - base
            print(f"{sent:6d} chunks: resident {rss_mb():7.1f} MB, {grown:+6.2f} MB since chunk {10 * ENTITIES} "
                  f"({grown * 2**20 / (sent - 10 * ENTITIES):5.0f} B per chunk)", flush=True)
    rr.disconnect()
    print(f"files in {directory}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
