"""Package trained runs as the shipped models (``mono3r/weights/``), with their recipe.

    python -m mono3r.train.ship --pairwise-run RUN --monocular-run RUN --mono3r-run RUN \\
        [--dust3r-run RUN] [--out mono3r/weights]

``mono3r-mini.safetensors``: the ``mono3r`` stage's model (all parts) in float16, its header's
``recipe`` summarising every stage's run (steps, pairs seen, wall time, final losses, data).
``dust3r-mini.safetensors``: the fair baseline's pairwise network, stored as the tensors that
differ from mono3r-mini's pairwise branch (the frozen encoder and first decoder blocks are
shared), so both fit the package budget.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import torch

from ..checkpoints.registry import WEIGHTS_DIR
from ..checkpoints.state_dict import save_ours


def run_summary(run: Path) -> dict:
    """Steps, pairs seen, wall time and the last logged losses of a training run folder."""
    info = json.loads((run / "run.json").read_text())
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if x.strip()]
    last = log[-1] if log else {}
    steps = info["position"]["step"]
    pairs = steps * info["batch_size"] * info["world_size"]
    return {
        "stage": info["stage"],
        "steps": steps,
        "pairs_seen": pairs,
        "epochs": info["position"]["epoch"],
        "wall_time_s": round(sum(_segments(log)), 1),
        "final": {k: round(v, 4) for k, v in last.items() if k not in ("step", "lr", "epoch", "time_s")},
    }


def _segments(log: list[dict]) -> list[float]:
    """Wall time of a run resumed in several stretches: ``time_s`` restarts at each resume."""
    total, prev = [], 0.0
    for rec in log:
        t = rec["time_s"]
        if t < prev:
            total.append(prev)
        prev = t
    return [*total, prev]


def ship(
    pairwise_run, monocular_run, mono3r_run, dust3r_run=None, out=WEIGHTS_DIR, data: str = "", hardware: str = ""
) -> dict:
    from ..checkpoints.dust3r import load_pairwise
    from ..checkpoints.mono3r import save_mono3r
    from ..models import Mono3R

    out = Path(out)
    runs = {"pairwise": pairwise_run, "monocular": monocular_run, "mono3r": mono3r_run}
    recipe = {
        "name": "mono3r-mini",
        "trained_on": data or "mono3r.data.synthetic scenes, seeds in the train split only",
        "hardware": hardware or f"{platform.machine()} CPU, {torch.get_num_threads()} threads",
        "stages": {k: run_summary(Path(v)) for k, v in runs.items()},
    }
    model = Mono3R.load(Path(mono3r_run) / "model.safetensors")
    save_mono3r(model, out / "mono3r-mini.safetensors", recipe=recipe, dtype=torch.float16)
    result = {"mono3r-mini": recipe}
    if dust3r_run is not None:
        net = load_pairwise(Path(dust3r_run) / "model.safetensors")
        base_recipe = {
            "name": "dust3r-mini",
            "fair_baseline_of": "mono3r-mini: same pairwise pretraining, same fine-tuning steps, no monocular branch",
            "stages": {"pairwise": recipe["stages"]["pairwise"], "finetune": run_summary(Path(dust3r_run))},
        }
        save_ours(
            out / "dust3r-mini.safetensors",
            net,
            "pairwise",
            net.cfg.to_dict(),
            recipe=base_recipe,
            dtype=torch.float16,
            base={"name": "mono3r-mini", "prefix": "pairwise."},
        )
        result["dust3r-mini"] = base_recipe
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pairwise-run", required=True)
    p.add_argument("--monocular-run", required=True)
    p.add_argument("--mono3r-run", required=True)
    p.add_argument("--dust3r-run")
    p.add_argument("--data", default="", help="one line describing the training data")
    p.add_argument("--hardware", default="", help="one line describing where and in what precision it trained")
    p.add_argument("--out", default=str(WEIGHTS_DIR))
    a = p.parse_args(argv)
    res = ship(a.pairwise_run, a.monocular_run, a.mono3r_run, a.dust3r_run, a.out, a.data, a.hardware)
    for name in res:
        f = Path(a.out) / f"{name}.safetensors"
        print(f"{f}: {f.stat().st_size / 1e6:.1f} MB")
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
