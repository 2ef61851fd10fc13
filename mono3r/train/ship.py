"""Package trained runs as the shipped models (``mono3r/weights/``), with their recipe.

    python -m mono3r.train.ship --pairwise-run RUN [--pairwise-run RUN ...] --monocular-run RUN \\
        [--monocular-run RUN ...] --mono3r-run RUN [--mono3r-run RUN ...] [--dust3r-run RUN] [--out mono3r/weights]

``mono3r-mini.safetensors``: the ``mono3r`` stage's model (all parts) in float16, its header's
``recipe`` summarising every stage's run (steps, pairs seen, wall time, final losses, data).
``dust3r-mini.safetensors``: the fair baseline's pairwise network, stored as the tensors that
differ from mono3r-mini's pairwise branch (the frozen encoder and first decoder blocks are
shared), so both fit the package budget; a digest of the shared tensors in its header makes
loading it against another mono3r-mini fail loudly.

    python -m mono3r.train.ship --swap-pairwise RUN [--swap-pairwise RUN ...] [--out mono3r/weights]

continues the shipped models instead: the last ``RUN``'s pairwise network (runs in order, each
``--init`` from the previous one, the first from the shipped ``dust3r-mini``) becomes both
``dust3r-mini`` and ``mono3r-mini``'s pairwise branch; the monocular branch and the refiner
stay, and the recipe records the stretches.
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


def stage_summary(runs: list) -> dict:
    """One stage's summary from its runs in order, each started from the previous one's weights
    (``--init``), so their steps, pairs and wall times add up."""
    parts = [run_summary(Path(r)) for r in runs]
    if len(parts) == 1:
        return parts[0]
    return {
        "stage": parts[-1]["stage"],
        "steps": sum(p["steps"] for p in parts),
        "pairs_seen": sum(p["pairs_seen"] for p in parts),
        "wall_time_s": round(sum(p["wall_time_s"] for p in parts), 1),
        "final": parts[-1]["final"],
        "stretches": parts,
    }


def _runs(arg) -> list:
    return [arg] if isinstance(arg, (str, Path)) else list(arg)


def ship(
    pairwise_run,
    monocular_run,
    mono3r_run,
    dust3r_run=None,
    out=WEIGHTS_DIR,
    data: str = "",
    hardware: str = "",
    swap_monocular: bool = False,
) -> dict:
    """Write ``mono3r-mini`` (from the last ``mono3r_run``) and, from ``dust3r_run``, ``dust3r-mini``.
    Each ``*_run`` is a run folder or a list of them (stretches, see :func:`stage_summary`).
    Without ``dust3r_run`` an existing ``dust3r-mini`` in ``out`` is kept: its weights are
    re-stored against the new ``mono3r-mini`` so that it stays the same network.

    ``swap_monocular``: the monocular branch is the last ``monocular_run``'s (its
    ``state.safetensors``, else ``model.safetensors``), not the one the ``mono3r`` stage trained
    against; the refiner then runs on a cue it was not trained with, and the recipe says so."""
    from ..checkpoints.dust3r import load_pairwise
    from ..checkpoints.mono3r import save_mono3r
    from ..checkpoints.state_dict import ours_recipe
    from ..models import Mono3R

    out = Path(out)
    runs = {"pairwise": _runs(pairwise_run), "monocular": _runs(monocular_run), "mono3r": _runs(mono3r_run)}
    recipe = {
        "name": "mono3r-mini",
        "trained_on": data or "mono3r.data.synthetic scenes, seeds in the train split only",
        "hardware": hardware or f"{platform.machine()} CPU, {torch.get_num_threads()} threads",
        "stages": {k: stage_summary(v) for k, v in runs.items()},
    }
    model = Mono3R.load(Path(runs["mono3r"][-1]) / "model.safetensors")
    if swap_monocular:
        from .stages import stage_weights

        state = _run_weights(Path(runs["monocular"][-1]))
        # the module itself, not its tensors: a grown backbone (train.grow) has other shapes
        model.monocular = stage_weights(state, "monocular").requires_grad_(False).eval()
        recipe["monocular_swapped_in"] = (
            f"the monocular branch is {state}'s, put in after the mono3r stage, whose refiner "
            "trained against an earlier monocular branch"
        )
    baseline = out / "dust3r-mini.safetensors"
    if dust3r_run is not None:
        net = load_pairwise(Path(dust3r_run) / "model.safetensors")
        base_recipe = {
            "name": "dust3r-mini",
            "fair_baseline_of": "mono3r-mini: same pairwise pretraining, same fine-tuning steps, no monocular branch",
            "stages": {"pairwise": recipe["stages"]["pairwise"], "finetune": run_summary(Path(dust3r_run))},
        }
    elif baseline.is_file():  # read before mono3r-mini, which it builds on, is replaced
        net, base_recipe = load_pairwise(baseline), ours_recipe(baseline)
    else:
        net = None
    save_mono3r(model, out / "mono3r-mini.safetensors", recipe=recipe, dtype=torch.float16)
    result = {"mono3r-mini": recipe}
    if net is not None:
        _save_baseline(baseline, net, base_recipe)
        result["dust3r-mini"] = base_recipe
    return result


def swap_pairwise(runs, out=WEIGHTS_DIR) -> dict:
    """Put the last of ``runs``' pairwise network (``state.safetensors``, else ``model.safetensors``)
    into the shipped models in ``out``: as ``dust3r-mini``, and as ``mono3r-mini``'s pairwise
    branch beside its monocular branch and refiner, which trained against an earlier pairwise
    branch (the recipe says so). ``runs`` continue the shipped ``dust3r-mini`` in order."""
    from ..checkpoints.mono3r import save_mono3r
    from ..checkpoints.state_dict import ours_recipe
    from ..models import Mono3R
    from .stages import stage_weights

    out, runs = Path(out), [Path(r) for r in _runs(runs)]
    state = _run_weights(runs[-1])
    net = stage_weights(state, "pairwise").eval()
    model = Mono3R.load(out / "mono3r-mini.safetensors")
    if net.cfg.to_dict() != model.pairwise.cfg.to_dict():
        raise ValueError(f"{state}: its pairwise config differs from mono3r-mini's pairwise branch")
    recipe = ours_recipe(out / "mono3r-mini.safetensors") or {}
    before = (ours_recipe(out / "dust3r-mini.safetensors") or {}).get("stages", {})
    continued = stage_summary(runs)
    base_recipe = {
        "name": "dust3r-mini",
        "fair_baseline_of": "mono3r-mini: the same pairwise network, without the monocular branch and refinement",
        "stages": before | {"continued": continued},
    }
    recipe.setdefault("stages", {})["pairwise_continued"] = continued
    recipe["pairwise_swapped_in"] = (
        f"the pairwise branch is {state}'s, dust3r-mini continued for {continued['steps']} steps on the "
        "pairwise stage alone; the refiner trained against an earlier pairwise branch"
    )
    model.pairwise.load_state_dict(net.state_dict())
    save_mono3r(model, out / "mono3r-mini.safetensors", recipe=recipe, dtype=torch.float16)
    _save_baseline(out / "dust3r-mini.safetensors", net, base_recipe)
    return {"mono3r-mini": recipe, "dust3r-mini": base_recipe}


def _save_baseline(path: Path, net, recipe: dict) -> None:
    """``dust3r-mini`` in float16, as the tensors that differ from mono3r-mini's pairwise branch."""
    base = {"name": "mono3r-mini", "prefix": "pairwise."}
    save_ours(path, net, "pairwise", net.cfg.to_dict(), recipe=recipe, dtype=torch.float16, base=base)


def _run_weights(run: Path) -> Path:
    """A run folder's weights: its ``state.safetensors``, else its ``model.safetensors``."""
    found = next((f for f in (run / "state.safetensors", run / "model.safetensors") if f.is_file()), None)
    if found is None:
        raise FileNotFoundError(f"{run}: no state.safetensors or model.safetensors to swap in")
    return found


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pairwise-run", action="append", help="repeat for stretches, each --init from the last")
    p.add_argument("--monocular-run", action="append", help="repeat as --pairwise-run")
    p.add_argument("--mono3r-run", action="append", help="repeat as --pairwise-run")
    p.add_argument("--dust3r-run")
    p.add_argument("--data", default="", help="one line describing the training data")
    p.add_argument("--hardware", default="", help="one line describing where and in what precision it trained")
    p.add_argument("--out", default=str(WEIGHTS_DIR))
    p.add_argument(
        "--swap-monocular",
        action="store_true",
        help="use the last --monocular-run's branch (state.safetensors) instead of the one the mono3r run trained with",
    )
    p.add_argument(
        "--swap-pairwise",
        action="append",
        metavar="RUN",
        help="instead of the runs above: continue the shipped dust3r-mini with these runs, in order, and put the "
        "last one's network into both shipped models",
    )
    a = p.parse_args(argv)
    stage_runs = {"--pairwise-run": a.pairwise_run, "--monocular-run": a.monocular_run, "--mono3r-run": a.mono3r_run}
    if a.swap_pairwise:
        given = [flag for flag, runs in stage_runs.items() if runs] + ["--dust3r-run"] * bool(a.dust3r_run)
        if given or a.swap_monocular:
            p.error(f"--swap-pairwise keeps the shipped runs: leave out {', '.join(given) or '--swap-monocular'}")
        res = swap_pairwise(a.swap_pairwise, a.out)
    else:
        missing = [flag for flag, runs in stage_runs.items() if not runs]
        if missing:
            p.error(f"the following arguments are required: {', '.join(missing)} (or --swap-pairwise)")
        res = ship(
            a.pairwise_run, a.monocular_run, a.mono3r_run, a.dust3r_run, a.out, a.data, a.hardware, a.swap_monocular
        )
    for name in res:
        f = Path(a.out) / f"{name}.safetensors"
        print(f"{f}: {f.stat().st_size / 1e6:.1f} MB")
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
