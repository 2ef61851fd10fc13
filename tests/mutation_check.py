"""A small mutation check of the paper-specific wiring (run on demand, not collected by pytest).

    python tests/mutation_check.py [--only NAME ...]

Each mutation is a one-line change to a copy of the repository; the default test files that
guard that wiring are run against the copy (they are part of the default run, so what they
catch the default run catches). An unmutated copy is run first and must pass. A mutation is
*caught* only when tests fail. Prints one line per mutation and a summary; exits 1 if any
survives or errors.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TESTS = ["tests/test_wiring.py", "tests/test_train.py", "tests/test_mono3r.py"]

# name: (file, original line fragment, replacement)
MUTATIONS = {
    "view 2 aligned to view 1's pointmap": (
        "mono3r/models/mono3r.py",
        "((p1, out.conf1, c1), (p2, out.conf2, c2))",
        "((p1, out.conf1, c1), (p1, out.conf2, c2))",
    ),
    "MoGe mask dropped from the Sim(3) weights": (
        "mono3r/models/mono3r.py",
        "wgt = conf.detach() * c.mono.valid.to(conf.dtype)",
        "wgt = conf.detach()",
    ),
    "confidence dropped from the Sim(3) weights": (
        "mono3r/models/mono3r.py",
        "wgt = conf.detach() * c.mono.valid.to(conf.dtype)",
        "wgt = c.mono.valid.to(conf.dtype)",
    ),
    "mono feature zeroed before the refiner": (
        "mono3r/models/mono3r.py",
        "mono_feat=(c1.mono.feature, c2.mono.feature)",
        "mono_feat=(c1.mono.feature * 0, c2.mono.feature * 0)",
    ),
    "one decoder block trained instead of two": (
        "mono3r/models/mono3r.py",
        "TRAINED_DECODER_BLOCKS = 2",
        "TRAINED_DECODER_BLOCKS = 1",
    ),
    "one decoder block trained in the mono3r stage": (
        "mono3r/train/stages.py",
        "k = 2 if spec.train_decoder_blocks is None else spec.train_decoder_blocks",
        "k = 1 if spec.train_decoder_blocks is None else spec.train_decoder_blocks",
    ),
    "-alpha log w removed from L_pair": (
        "mono3r/train/losses.py",
        "c1 = l1 * conf1 - alpha * torch.log(conf1)",
        "c1 = l1 * conf1",
    ),
    "resume without the optimizer state": (
        "mono3r/train/state.py",
        'opt.load_state_dict({"state": state, "param_groups": groups})',
        "pass",
    ),
    "global alignment fed P^0 instead of P^N": (
        "mono3r/models/mono3r.py",
        "pts1=iterates[-1][0],",
        "pts1=iterates[0][0],",
    ),
    "hidden state h0 = 0": (
        "mono3r/models/refine.py",
        "hidden = torch.tanh(_cat([F.avg_pool2d(c.to(dt), s) for c in mono_chunks]))",
        "hidden = 0 * torch.tanh(_cat([F.avg_pool2d(c.to(dt), s) for c in mono_chunks]))",
    ),
    "gamma weights reversed": (
        "mono3r/train/losses.py",
        "gamma ** (n - 1 - v) * t",
        "gamma**v * t",
    ),
    "refiner left out of the trained set": (
        "mono3r/models/mono3r.py",
        "            self.refiner,\n        ]",
        "        ]",
    ),
    "resume restarts the data order": (
        "mono3r/train/loop.py",
        "batch_sampler=batches[pos.batch :],",
        "batch_sampler=batches,",
    ),
}


def run(name: str, mutation: tuple[str, str, str] | None, workdir: Path) -> tuple[str, float]:
    """Apply one mutation (``None``: none) to a fresh copy and run the guarding tests there.

    Returns ``("caught" | "SURVIVED" | "ERROR", seconds)``. Only failing *tests* count as a
    catch: a collection error or crash is reported as ERROR, since it says nothing about
    whether a test guards the wire.
    """
    copy = workdir / "repo"
    if copy.exists():
        shutil.rmtree(copy)
    shutil.copytree(REPO, copy, ignore=shutil.ignore_patterns(".git", ".venv", "__pycache__", "*.egg-info", "out"))
    if mutation is not None:
        file, old, new = mutation
        src = copy / file
        text = src.read_text()
        if text.count(old) != 1:
            raise SystemExit(f"{name}: {old!r} occurs {text.count(old)} times in {file} (update this script)")
        src.write_text(text.replace(old, new))
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *TESTS],
        cwd=copy,
        env={"PYTHONPATH": str(copy), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "2"},
        capture_output=True,
        text=True,
    )
    dt = time.perf_counter() - t0
    tail = proc.stdout.strip().splitlines()[-1:] or [""]
    if proc.returncode == 0:
        return "SURVIVED", dt
    if proc.returncode == 1 and " failed" in tail[0]:
        return "caught", dt
    print(proc.stdout[-3000:], proc.stderr[-3000:], sep="\n", file=sys.stderr)
    return "ERROR", dt


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--only", nargs="*", help="substrings of mutation names to run")
    a = p.parse_args()
    todo = {k: v for k, v in MUTATIONS.items() if not a.only or any(s in k for s in a.only)}
    results: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as d:
        # The unmutated copy must pass, or a "catch" below would mean nothing.
        status, dt = run("baseline", None, Path(d))
        print(f"baseline {dt:6.1f} s  unmutated copy: {'passes' if status == 'SURVIVED' else status}", flush=True)
        if status != "SURVIVED":
            return 2
        for name, m in todo.items():
            status, dt = run(name, m, Path(d))
            results[name] = status
            print(f"{status:8s} {dt:6.1f} s  {name}", flush=True)
    caught = sum(s == "caught" for s in results.values())
    print(f"{caught} of {len(todo)} mutations caught")
    return 0 if caught == len(todo) else 1


if __name__ == "__main__":
    raise SystemExit(main())
