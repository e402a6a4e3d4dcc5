"""The allocator's share of a match: the same match with the allocation it runs with
(``shipped``: ``service.core.allocator``, freed blocks reused within a strip), with glibc's own
(``defaults``) and with the mmap threshold fixed at 1 MiB (``fixed1m``: what ran before
2026-12-25), each in its own child process, alternating: wall, user and system seconds and minor
page faults of the best timed run, peak RSS of the child (one untimed match first, for
compilation and caches). ``allocator.release`` runs after each strip in every mode.

Run: ``python -m benchmarks.allocator [--pair aerial|teddy] [--spec fusion:0] [--repeats 2]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile

CHILD = """
import json, resource, sys, tempfile, time
from pathlib import Path
from benchmarks.peers import aerial_pair, middlebury_pair, ours_match
from service.core import allocator
mode, pair_name, spec, repeats, data, folder = sys.argv[1:7]
if mode != "shipped":
    allocator._tuned = False  # tune() then leaves glibc's defaults alone
if mode == "fixed1m":
    allocator._libc().mallopt(allocator.M_MMAP_THRESHOLD, 1 << 20)
folder = Path(tempfile.mkdtemp(dir=folder))
pair = aerial_pair(1024, folder) if pair_name == "aerial" else middlebury_pair(data, pair_name, folder)
ours_match(spec, pair, str(folder / "warm"))
rows = []
for r in range(int(repeats)):
    a = resource.getrusage(resource.RUSAGE_SELF)
    t = time.perf_counter()
    ours_match(spec, pair, str(folder / f"run{r}"))
    wall = time.perf_counter() - t
    b = resource.getrusage(resource.RUSAGE_SELF)
    rows.append({"wall": wall, "user": b.ru_utime - a.ru_utime, "sys": b.ru_stime - a.ru_stime,
                 "faults": b.ru_minflt - a.ru_minflt})
peak = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")) / 1024
print(json.dumps({"rows": rows, "peak_mb": peak}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pair", default="aerial", help="aerial (generated 1024^2) or a Middlebury scene")
    ap.add_argument("--spec", default="fusion:0", help="ours, as benchmarks.peers takes it")
    ap.add_argument("--repeats", type=int, default=2, help="timed matches per child")
    ap.add_argument("--rounds", type=int, default=2, help="children per mode, alternating")
    ap.add_argument("--data", default="../shared/data/middlebury-v2")
    ap.add_argument("--modes", nargs="+", default=["shipped", "defaults", "fixed1m"])
    args = ap.parse_args()
    got: dict[str, list[dict]] = {m: [] for m in args.modes}
    peaks: dict[str, float] = {m: 0.0 for m in args.modes}
    with tempfile.TemporaryDirectory() as tmp:  # the children's pairs and outputs
        for _ in range(args.rounds):
            for mode in got:
                cmd = [sys.executable, "-c", CHILD, mode, args.pair, args.spec, str(args.repeats), args.data, tmp]
                out = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)
                got[mode] += out["rows"]
                peaks[mode] = max(peaks[mode], out["peak_mb"])
    print(f"{args.pair}, {args.spec}: best of {args.rounds * args.repeats} matches per mode")
    for mode, rows in got.items():
        best = min(rows, key=lambda r: r["wall"])
        print(
            f"  {mode:9s} wall {best['wall']:6.2f} s  user {best['user']:6.2f} s  sys {best['sys']:5.2f} s"
            f"  faults {best['faults']:8d}  peak {peaks[mode]:6.0f} MiB"
        )
    ratio = min(r["wall"] for r in got["shipped"]) / min(r["wall"] for r in got["defaults"])
    print(f"  shipped / defaults wall: x{ratio:.2f}")
    if "fixed1m" in got:
        ratio = min(r["wall"] for r in got["shipped"]) / min(r["wall"] for r in got["fixed1m"])
        print(f"  shipped / fixed1m wall: x{ratio:.2f}")


if __name__ == "__main__":
    main()
