"""Per-stage time of whole runs (``metrics.json``'s ``timings_s``), optionally of two code
versions side by side in one session.

Each run is ``recon run`` in a fresh process (the way a sweep worker starts), at the default
settings unless ``--set`` says otherwise; the table has the median of ``--runs`` runs per stage
and the machine load before and after. ``--against PATH`` also times the ``recon`` package
under ``PATH`` (e.g. a worktree's ``python/`` folder at an older commit), alternating with this
one run by run, so both see the same machine. The per-stage peers (render vs TinyRenderer,
fusion vs Open3D, GPIS vs scikit-learn, the evaluation before and after) are in the other
benches of this folder.

Usage: ``python benches/bench_pipeline.py [--object 003_cracker_box] [--planner recon-aware]
[--seed 0] [--runs 2] [--against PATH] [--set KEY=VALUE ...]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
LAUNCH = "import sys; from recon.cli import main; sys.exit(main(sys.argv[1:]))"


def _run(python_path: str | None, args: argparse.Namespace, out: Path) -> dict:
    import os

    env = dict(os.environ)
    if python_path:
        env["PYTHONPATH"] = python_path
    cmd = [sys.executable, "-c", LAUNCH, "run", "--object", args.object, "--planner",
           args.planner, "--seed", str(args.seed), "--out", str(out)]
    for item in args.set or []:
        cmd += ["--set", item]
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    return json.loads((out / "metrics.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--object", default="003_cracker_box")
    ap.add_argument("--planner", default="recon-aware")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--against", default=None, help="PYTHONPATH of another recon to time")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE")
    args = ap.parse_args()
    if args.runs < 1:
        ap.error("--runs must be >= 1")
    versions = {"this": str(HERE.parent / "python")}
    if args.against:
        versions["against"] = str(Path(args.against).resolve())
    uptime = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(f"load before: {uptime}")
    results: dict[str, list[dict]] = {name: [] for name in versions}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            for name, path in versions.items():
                results[name].append(_run(path, args, Path(tmp) / f"{name}{i}"))
    uptime = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    stages = list(results["this"][0]["timings_s"])
    names = list(versions)
    print(f"{args.object}, {args.planner}, seed {args.seed}; median of {args.runs} runs; code: "
          + ", ".join(f"{n} = {results[n][0].get('code_version')}" for n in names))
    print("| stage | " + " | ".join(names)
          + (" | against / this |" if len(names) > 1 else " |"))
    print("|---|" + "---|" * (len(names) + (len(names) > 1)))
    for stage in stages:
        med = [statistics.median(r["timings_s"][stage] for r in results[n]) for n in names]
        ratio = f" | {med[1] / med[0]:.2f}x" if len(med) > 1 and med[0] > 0 else ""
        print(f"| {stage} | " + " | ".join(f"{m:.2f} s" for m in med) + ratio + " |")
    for n in names:
        m = results[n][0]
        print(f"{n}: Hausdorff mean {m.get('hausdorff_mean_mm'):.4f} mm, "
              f"F@5 {m.get('fscore_5mm'):.4f}, success {m.get('success')}")
    print(f"load after: {uptime}")


if __name__ == "__main__":
    main()
