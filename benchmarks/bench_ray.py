"""What a search trial costs on Ray against the local worker pool (issue "Nothing lost,
part two", item 5: at most twice).

Both run the same search (same data, space, budget and seed; ``--trials`` trials of
``--epochs`` epochs, 2 workers) on this machine: once with penndyn's local pool of warm
worker processes, once on a local Ray head with 2 CPUs (``ray start --head``). Printed:
the wall time of each search, its trials per minute, the mean child training seconds
(the journal's, the same work in both) and the ratio of wall time per trial, Ray over
local. The order alternates over ``--rounds`` rounds and the median ratio is quoted.

    python benchmarks/bench_ray.py [--trials 8] [--epochs 2] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _ray_head() -> tuple[str, dict, str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(16)}
    short = tempfile.mkdtemp(prefix="ray", dir="/tmp")
    subprocess.run(["ray", "start", "--head", "--node-ip-address=127.0.0.1",
                    f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
                    "--disable-usage-stats", f"--temp-dir={short}"], env=env, check=True,
                   capture_output=True, timeout=300)
    return f"127.0.0.1:{port}", env, short


def _search(data: Path, out: Path, args, env: dict, ray: str | None) -> dict:
    cmd = [sys.executable, "-m", "penndyn", "search", str(data), "--trials",
           str(args.trials), "--epochs", str(args.epochs), "--widths", "0,8,16,32",
           "--max-layers", "2", "--alphas", "1,10", "--workers", "2", "--method", "random",
           "--out", str(out)] + (["--ray", ray] if ray else [])
    start = time.perf_counter()
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=3600)
    wall = time.perf_counter() - start
    if run.returncode != 0:
        raise SystemExit(f"search failed: {run.stderr.strip()[-500:]}")
    journal = [json.loads(line) for line in (out / "journal.jsonl").read_text().splitlines()
               if line.strip()]
    trained = [t for t in journal if t["trained"]]
    return {"wall_s": wall, "trials": len(journal), "trained": len(trained),
            "child_s": statistics.mean(t["seconds"] for t in trained) if trained else 0.0}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, default=8)
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    if shutil.which("ray") is None:
        raise SystemExit("Ray is not installed: pip install 'penndyn[ray]'")
    from penndyn import robots, sim

    work = Path(tempfile.mkdtemp(prefix="bench-ray-"))
    robot = robots.load("robot-friction")
    refs = sim.random_trajectories(robot, 3, 6.0, "mixed", seed=2)
    data = work / "data.npz"
    sim.simulate(robot, refs, 6.0, 40.0, seed=2).save(data)
    address, env, short = _ray_head()
    rows = []
    try:
        for r in range(args.rounds):
            order = ("local", "ray") if r % 2 == 0 else ("ray", "local")
            for how in order:
                got = _search(data, work / f"{how}-{r}", args, env,
                              address if how == "ray" else None)
                got.update(how=how, round=r)
                rows.append(got)
                print(f"round {r} {how:5s}: {got['wall_s']:6.1f} s for {got['trials']} "
                      f"trials ({got['trained']} trained, child training "
                      f"{got['child_s']:.2f} s each), {60 * got['trials'] / got['wall_s']:.1f}"
                      " trials/min", flush=True)
    finally:
        subprocess.run(["ray", "stop", "--force"], env=env, capture_output=True, timeout=300)
        shutil.rmtree(short, ignore_errors=True)
        shutil.rmtree(work, ignore_errors=True)
    ratios = []
    for r in range(args.rounds):
        per = {row["how"]: row["wall_s"] / row["trials"] for row in rows if row["round"] == r}
        ratios.append(per["ray"] / per["local"])
    ratio = statistics.median(ratios)
    print(f"wall time per trial, Ray / local: {', '.join(f'{x:.2f}' for x in ratios)} "
          f"(median {ratio:.2f}; the bar: <= 2): {'meets' if ratio <= 2 else 'MISSES'}")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "ratios": ratios}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
