"""What numpy's idle OpenBLAS workers cost a `cranio predict PHOTO` run, and what the CLI's
OPENBLAS_THREAD_TIMEOUT=4 saves (docs/runtime_python.md, "Start-up CPU").

    python benchmarks/bench_cli_start.py [--rounds 7]

Each round runs, in fresh processes and alternating: `import numpy` alone, and a whole `python -m cranio
predict tests/fixtures/photos/astronaut.png -o TMP -q`, once as the CLI runs now (it sets the timeout
unless the environment has one) and once with OPENBLAS_THREAD_TIMEOUT=28 (OpenBLAS's default: the workers
spin ~2^28 cycles before they sleep, as before the CLI set it). CPU = the child's user + system time
(getrusage of the children), wall = its elapsed time; medians over the rounds.
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from recorded import REPO


def child(cmd: list, env: dict) -> tuple:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, capture_output=True)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=7)
    a = ap.parse_args()
    base = {k: v for k, v in os.environ.items() if k != "OPENBLAS_THREAD_TIMEOUT"}
    envs = {"CLI as shipped (timeout 4)": base, "OPENBLAS_THREAD_TIMEOUT=28 (OpenBLAS default)":
            {**base, "OPENBLAS_THREAD_TIMEOUT": "28"}}
    photo = REPO / "tests/fixtures/photos/astronaut.png"
    res: dict = {}
    with tempfile.TemporaryDirectory() as td:
        for r in range(a.rounds):
            for name, env in envs.items():
                imp_env = env if "OPENBLAS_THREAD_TIMEOUT" in env else {**env, "OPENBLAS_THREAD_TIMEOUT": "4"}
                res.setdefault(("import numpy", name), []).append(child([sys.executable, "-c", "import numpy"], imp_env))
                out = Path(td) / f"out{r}_{len(res)}"
                res.setdefault(("cranio predict PHOTO", name), []).append(
                    child([sys.executable, "-m", "cranio", "predict", str(photo), "-o", str(out), "-q"], env))
    print(f"load average {os.getloadavg()[0]:.2f}, {a.rounds} rounds, medians")
    for (what, name), v in res.items():
        cpu, wall = np.median([x[0] for x in v]), np.median([x[1] for x in v])
        print(f"{what:<22} {name:<46} CPU {cpu * 1e3:7.0f} ms   wall {wall * 1e3:7.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
