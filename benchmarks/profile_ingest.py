"""Where ingest time goes for one synthetic log: cProfile cumulative times of the main stages.

Usage:  python benchmarks/profile_ingest.py [--minutes 8.5] [--format parquet|mcap]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import tempfile
from pathlib import Path

from bcsac.ingest.pipeline import ingest
from bcsac.synth import SynthConfig
from bcsac.synth.corpus import write_corpus

STAGES = {
    "read_unit": "read (decode to RawLog)",
    "resample_tracks": "resample",
    "clip_map": "map clipping",
    "select_agents": "agent selection",
    "write_parts": "write Parquet parts",
    "sha256_file": "checksums",
    "segment_log": "segment_log (all of segmenting)",
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--minutes", type=float, default=8.5)
    p.add_argument("--format", default="parquet", choices=["parquet", "mcap"])
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "logs"
        write_corpus(src, SynthConfig(num_logs=1, minutes=args.minutes), args.format)
        ingest(src, Path(tmp) / "warm")
        prof = cProfile.Profile()
        prof.runcall(ingest, src, Path(tmp) / "ds")
    stats = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    total = max(v[3] for v in stats.values())
    print(f"one {args.minutes:g}-minute {args.format} log, ingest total {total:.3f} s")
    for (_, _, name), v in sorted(stats.items(), key=lambda kv: -kv[1][3]):
        if name in STAGES:
            print(f"  {STAGES[name]:34s} {v[3]:.3f} s")


if __name__ == "__main__":
    main()
