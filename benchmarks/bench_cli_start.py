"""What numpy's idle OpenBLAS workers cost a `cranio predict PHOTO` run, and what the CLI's
OPENBLAS_THREAD_TIMEOUT=4 saves (docs/runtime_python.md, "Start-up CPU").

    python benchmarks/bench_cli_start.py [--rounds 7]

Before the rounds one run writes bytecode. Each round runs, in fresh processes and alternating: `import numpy` alone, and a whole `python -m cranio
predict tests/fixtures/photos/astronaut.png -o TMP -q`, once as the CLI runs now (it sets the timeout
unless the environment has one) and once with OPENBLAS_THREAD_TIMEOUT=28 (OpenBLAS's default: the workers
spin ~2^28 cycles before they sleep, as before the CLI set it). CPU = the child's user + system time
(getrusage of the children), wall = its elapsed time; medians over the rounds.

    python benchmarks/bench_cli_start.py --cache [--rounds 7] [--cpp build/cpp/cranio-cli]

instead times the CLIs' default session cache (docs/session_cache.md): each round runs the same whole
`predict PHOTO` with `--no-session-cache`, on an empty cache (the first run ever: it writes the entries) and
on a warm one, under a temporary HOME (CRANIO_SESSION_CACHE unset), for `python -m cranio` and, with --cpp,
cranio-cli.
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

from recorded import REPO, bytecode_env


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
    ap.add_argument("--cache", action="store_true", help="time the CLIs' default session cache instead")
    ap.add_argument("--cpp", type=Path, help="with --cache: also this cranio-cli")
    a = ap.parse_args()
    if a.cache:
        return cache_rounds(a.rounds, a.cpp)
    base = bytecode_env({k: v for k, v in os.environ.items() if k != "OPENBLAS_THREAD_TIMEOUT"})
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


def cache_rounds(rounds: int, cpp) -> int:
    photo = REPO / "tests/fixtures/photos/astronaut.png"
    clis = {"cranio predict": [sys.executable, "-m", "cranio"]}
    if cpp is not None:
        clis["cranio-cli predict"] = [str(cpp)]
    res: dict = {}
    with tempfile.TemporaryDirectory() as td:
        env = bytecode_env({k: v for k, v in os.environ.items() if k not in ("CRANIO_SESSION_CACHE", "XDG_CACHE_HOME")})
        env["PYTHONPATH"] = os.pathsep.join([str(REPO / "sdk"), env.get("PYTHONPATH", "")])
        child([*clis["cranio predict"], "--version"], env)  # bytecode written before the first timed run
        for r in range(rounds):
            for name, cmd in clis.items():
                home = Path(td) / f"home{r}_{name.split()[0]}"
                home.mkdir()
                henv = {**env, "HOME": str(home)}
                base = [*cmd, "predict", str(photo), "-q", "--bundle", str(REPO / "sdk/cranio/models/default")]
                for mode, extra in (("--no-session-cache", ["--no-session-cache"]), ("empty cache (writes it)", []),
                                    ("warm cache", [])):
                    out = home / f"out_{mode.split()[0].strip('-')}"
                    res.setdefault((name, mode), []).append(child([*base, "-o", str(out), *extra], henv))
    print(f"load average {os.getloadavg()[0]:.2f}, {rounds} rounds, medians (min)")
    for (name, mode), v in res.items():
        cpu, wall = [x[0] for x in v], [x[1] for x in v]
        print(f"{name:<20} {mode:<26} CPU {np.median(cpu) * 1e3:5.0f} ({min(cpu) * 1e3:4.0f}) ms   "
              f"wall {np.median(wall) * 1e3:5.0f} ({min(wall) * 1e3:4.0f}) ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
