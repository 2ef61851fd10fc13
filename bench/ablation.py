"""The paper's ablation table in miniature (its Table "Ablation study"), rerun by one command.

    python bench/ablation.py --pairwise P.safetensors --monocular M.safetensors --data DIR [--data DIR2] \
        [--steps 120] [--batch-size 8] [--limit 12] [--out runs/ablation] [--rows N=1,N=2,...]

Each row is one ``mono3r train --stage mono3r`` run from the same pairwise and monocular
checkpoints with the same budget (steps, batch, learning rate, data, seed); only what the row
varies differs:

| row | what it varies |
| --- | --- |
| N=1 .. N=4 | refinement iterations N (last 2 decoder blocks + heads + refiner trained) |
| Opt.1 | heads + refiner trained (no decoder block) |
| Opt.2 | the refiner alone |
| Variant 1 | no refiner: the mono pointmap as 3 more input channels; encoder, decoder, heads trained |
| Variant 2 | no refiner: mono features fused at decoder blocks 0, L/3, 2L/3, L-1; decoder, heads trained |
| DUSt3R (k=2) | no monocular branch: the last 2 decoder blocks + heads (the fair baseline of N=2) |
| DUSt3R (all) | no monocular branch: the whole network (the control of Variant 1, which trains it all) |
| N=2 (wide refiner) | capacity: N=2, the refiner's condition, point and head widths x2 (``--refiner-width 2``) |
| N=2 (hard mix) | the data mix: N=2 trained on ``--data`` plus the ``--hard-data`` sets (e.g. scenes made with \
``mono3r synth --texture-mix textureless`` and ``repetitive``) |
| DUSt3R hard mix (k=2) | the fair control of N=2 (hard mix): DUSt3R (k=2) on the same data |

Then every row is scored in one ``mono3r eval --benchmark synthetic-heldout`` pass (resumable:
finished sequences are kept) and ``docs/ablation.md`` is written: pose (mAA@30, RRA@15,
RTA@15), point-cloud accuracy and completeness (means), depth AbsRel overall and on textureless /
repetitive pixels, and training time. A row whose run folder already holds its final step is not
retrained. ``--shard I/N`` scores only every N-th sequence (see ``mono3r eval --shard``) and
writes no table, so N processes share the scoring; a last run without it writes the table. The
variants are ``mono3r train --stage mono3r --fusion input|decoder``
(:mod:`mono3r.models.fusion`).
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# Each row's own arguments; the mono3r-stage rows also get --pairwise and --monocular, the
# pairwise-stage (control) rows --init with the same pairwise checkpoint.
ROWS = {
    "N=1": ["--stage", "mono3r", "--refine-iters", "1"],
    "N=2": ["--stage", "mono3r", "--refine-iters", "2"],
    "N=3": ["--stage", "mono3r", "--refine-iters", "3"],
    "N=4": ["--stage", "mono3r", "--refine-iters", "4"],
    "Opt.1": ["--stage", "mono3r", "--refine-iters", "2", "--trainable", "heads-refiner"],
    "Opt.2": ["--stage", "mono3r", "--refine-iters", "2", "--trainable", "refiner"],
    "Variant 1": ["--stage", "mono3r", "--fusion", "input"],
    "Variant 2": ["--stage", "mono3r", "--fusion", "decoder"],
    "DUSt3R (k=2)": ["--stage", "pairwise", "--train-decoder-blocks", "2"],
    "DUSt3R (all)": ["--stage", "pairwise"],
    "N=2 (wide refiner)": ["--stage", "mono3r", "--refine-iters", "2", "--refiner-width", "2"],
    "N=2 (hard mix)": ["--stage", "mono3r", "--refine-iters", "2"],
    "DUSt3R hard mix (k=2)": ["--stage", "pairwise", "--train-decoder-blocks", "2"],
}
# Each row's fair control where one was trained alike (same parts, data and budget), without
# the monocular branch: the table's second part gives the row's change against it.
CONTROLS = {
    "N=1": "DUSt3R (k=2)",
    "N=2": "DUSt3R (k=2)",
    "N=3": "DUSt3R (k=2)",
    "N=4": "DUSt3R (k=2)",
    "N=2 (wide refiner)": "DUSt3R (k=2)",
    "Variant 1": "DUSt3R (all)",
    "N=2 (hard mix)": "DUSt3R hard mix (k=2)",
}
HARD_MIX_ROWS = ("N=2 (hard mix)", "DUSt3R hard mix (k=2)")
DEPTH_COLUMNS = ["absrel@all", "absrel@textureless", "absrel@repetitive"]
COLUMNS = ["mAA@30", "RRA@15", "RTA@15", "acc_mean", "comp_mean", *DEPTH_COLUMNS]


def _folder(row: str) -> str:
    return "".join(c for c in row if c.isalnum())


def _finished(run: Path, steps: int) -> bool:
    info = run / "run.json"
    return info.is_file() and json.loads(info.read_text())["position"]["step"] >= steps


def _train_time(run: Path) -> float:
    from mono3r.train.ship import _segments

    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if x.strip()]
    return sum(_segments(log))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pairwise", required=True, help="the trained pairwise checkpoint every row starts from")
    p.add_argument("--monocular", required=True, help="the trained (frozen) monocular checkpoint")
    p.add_argument("--data", action="append", required=True, help="training data (repeatable, DIR[:WEIGHT])")
    p.add_argument(
        "--hard-data", action="append", default=[], help="more data for the hard-mix rows (repeatable, DIR[:WEIGHT])"
    )
    p.add_argument("--steps", type=int, default=120, help="optimizer steps per row (default 120)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--refiner-lr-mult", type=float, default=1.0)
    p.add_argument("--limit", type=int, default=12, help="held-out sequences scored (default 12 of 36)")
    p.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated rows of {', '.join(ROWS)}")
    p.add_argument("--shard", metavar="I/N", help="score only sequences I, I+N, ... and write no table")
    p.add_argument("--out", default=str(REPO / "runs" / "ablation"))
    p.add_argument("--doc", default=str(REPO / "docs" / "ablation.md"))
    a = p.parse_args(argv)
    rows = [r.strip() for r in a.rows.split(",") if r.strip()]
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        p.error(f"--rows: unknown {unknown}; expected some of {list(ROWS)}")
    if any(r in HARD_MIX_ROWS for r in rows) and not a.hard_data:
        p.error(f"--rows: {' and '.join(HARD_MIX_ROWS)} need --hard-data")
    out = Path(a.out)
    runs = {r: out / _folder(r) for r in rows}
    for r in rows:
        if _finished(runs[r], a.steps):
            print(f"{r}: already trained ({runs[r]})")
            continue
        cmd = [sys.executable, "-m", "mono3r.cli", "train", "--out", str(runs[r]), "--steps", str(a.steps)]
        if "mono3r" in ROWS[r]:
            cmd += ["--pairwise", a.pairwise, "--monocular", a.monocular, "--refiner-lr-mult", str(a.refiner_lr_mult)]
        else:
            cmd += ["--init", a.pairwise]
        cmd += ["--batch-size", str(a.batch_size), "--lr", str(a.lr), "--warmup", str(max(1, a.steps // 12))]
        cmd += ["--save-every", "20", "--log-every", "5", "--quiet"]
        for d in a.data + (a.hard_data if r in HARD_MIX_ROWS else []):
            cmd += ["--data", d]
        print(f"{r}: training ({' '.join(ROWS[r])})", flush=True)
        subprocess.run(cmd + ROWS[r], check=True)
    ev = out / "eval"
    first, *rest = rows
    cmd = [sys.executable, "-m", "mono3r.cli", "eval", "--benchmark", "synthetic-heldout", "--quiet"]
    cmd += ["--checkpoint", str(runs[first] / "model.safetensors"), "--out", str(ev), "--limit", str(a.limit)]
    for r in rest:
        cmd += ["--baseline", str(runs[r] / "model.safetensors")]
    cmd += ["--baseline", "none"] + (["--shard", a.shard] if a.shard else [])
    print("scoring every row on the held-out benchmark", flush=True)
    subprocess.run(cmd, check=True)
    if a.shard:
        return 0
    with open(ev / "summary.csv") as f:
        table = {row["method"]: row for row in csv.DictReader(f)}
    lines = [
        "# Ablation in miniature",
        "",
        f"Every row: {a.steps} steps x {a.batch_size} pairs from the same pairwise and monocular checkpoints, "
        f"lr {a.lr:g} (refiner x{a.refiner_lr_mult:g}); scored on the first {a.limit} sequences of "
        "`synthetic-heldout`. Regenerate with `python bench/ablation.py` (see its docstring).",
        *(
            [
                "The hard-mix rows train on the same data plus "
                + ", ".join(f"`{Path(d.rpartition(':')[0] or d).name}`" for d in a.hard_data)
                + " (more scenes dominated by textureless or repetitive surfaces), with the same budget."
            ]
            if any(r in HARD_MIX_ROWS for r in rows)
            else []
        ),
        "",
        "| row | " + " | ".join(COLUMNS) + " | train min (wall, shared CPU) |",
        "| --- | " + " | ".join("---" for _ in COLUMNS) + " | --- |",
    ]
    for r in rows:
        vals = table[str(runs[r] / "model.safetensors")]
        lines.append(
            f"| {r} | " + " | ".join(f"{float(vals[c]):.3f}" for c in COLUMNS) + f" | {_train_time(runs[r]) / 60:.1f} |"
        )
    paired = [r for r in rows if CONTROLS.get(r) in rows]
    if paired:
        lines += [
            "",
            "Against the fair control (the same parts trained on the same data for the same budget, without the "
            "monocular branch); depth error in % (negative: the monocular cues help), mAA@30 as a difference:",
            "",
            "| row | control | AbsRel all | textureless | repetitive | mAA@30 |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for r in paired:
            v, c = table[str(runs[r] / "model.safetensors")], table[str(runs[CONTROLS[r]] / "model.safetensors")]
            rel = [(float(v[k]) / float(c[k]) - 1) * 100 for k in DEPTH_COLUMNS]
            d_maa = float(v["mAA@30"]) - float(c["mAA@30"])
            lines.append(f"| {r} | {CONTROLS[r]} | " + " | ".join(f"{x:+.1f} %" for x in rel) + f" | {d_maa:+.3f} |")
    Path(a.doc).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
