"""Growing a trained monocular network deeper without changing what it computes.

A MoGe-1 network whose DINOv2 backbone has ``D`` blocks becomes one with ``D' > D`` blocks. Each
trained block keeps its order and is followed by ``new_blocks_after(D, D')[i]`` new blocks (the
``D' - D`` new ones spread evenly, the later trained blocks first). A new block's two residual
branches end in zeros (the attention's output projection and the MLP's second layer, weights and
biases), so it starts as the identity on the residual stream. The head reads the same trained
blocks as before (``intermediate_layers`` becomes the list of their new indices, the last of each
group), so the grown network computes exactly what the old one did, and training continues from
there with the deeper backbone: capacity for the shipped monocular branch without training it
from scratch (the new blocks hold all the new parameters).
"""

from __future__ import annotations

import torch

from ..models.monocular import MoGeV1

# Zeroed in a new block. Not the LayerScales: AdamW moves a parameter by about lr per step, so a
# LayerScale started near 0 would need ~1/lr steps to reach the trained blocks' ~1, while a zeroed
# output projection reaches the trained ones' entries (~0.035) in a few hundred steps, and its
# gradient (upstream gradient x the branch's input) is non-zero from the first step.
ZEROED = (".attn.proj.weight", ".attn.proj.bias", ".mlp.fc2.weight", ".mlp.fc2.bias")


def taken_layers(depth: int, layers: int | list[int]) -> list[int]:
    """The block indices ``intermediate_layers`` ``layers`` reads from a ``depth``-block backbone."""
    if isinstance(layers, int):
        return list(range(depth - layers, depth))
    return sorted(layers)


def new_blocks_after(old: int, new: int) -> list[int]:
    """How many new blocks follow each of ``old`` trained blocks in a ``new``-block backbone: the
    ``new - old`` spread evenly, the remainder after the last trained blocks (which feed the head)."""
    q, rem = divmod(new - old, old)
    return [q + (i >= old - rem) for i in range(old)]


def trained_block_indices(old: int, new: int) -> list[int]:
    """Where each of ``old`` trained blocks sits in a ``new``-block backbone: block ``i`` moves to
    ``at[i]``, and its group (it and the new blocks after it) ends at ``at[i] + extra[i]``, with
    ``extra = new_blocks_after(old, new)``."""
    extra = new_blocks_after(old, new)
    return [i + sum(extra[:i]) for i in range(old)]


def new_block_indices(old: int, new: int) -> list[int]:
    """Indices of the new blocks in a backbone grown from ``old`` to ``new`` blocks."""
    extra, at = new_blocks_after(old, new), trained_block_indices(old, new)
    return [at[i] + j + 1 for i in range(old) for j in range(extra[i])]


def deepen_monocular(model: MoGeV1, depth: int) -> MoGeV1:
    """A copy of ``model`` with a ``depth``-block backbone (``depth`` >= its current depth).

    Returns ``model`` itself when it already has ``depth`` blocks. The new blocks' weights are
    drawn by the backbone's own initialisation (torch's global RNG) but for ``ZEROED``.
    """
    if not isinstance(model, MoGeV1):
        raise TypeError(f"deepen_monocular takes a MoGeV1 network, not {type(model).__name__}")
    cfg = model.backbone.cfg
    old = len(model.backbone.blocks)
    if depth == old:
        return model
    if depth < old:
        raise ValueError(f"backbone depth {depth}: the network already has {old} blocks (it can only grow)")
    extra, at = new_blocks_after(old, depth), trained_block_indices(old, depth)
    config = dict(model.config)
    config["encoder_dims"] = dict(
        embed_dim=cfg.embed_dim,
        depth=depth,
        num_heads=cfg.num_heads,
        num_register_tokens=cfg.num_register_tokens,
        mlp_ratio=cfg.mlp_ratio,
    )
    config["intermediate_layers"] = [at[i] + extra[i] for i in taken_layers(old, model.intermediate_layers)]
    grown = MoGeV1(**config)
    state = {}
    for k, v in model.state_dict().items():
        if k.startswith("backbone.blocks."):
            i, rest = k[len("backbone.blocks.") :].split(".", 1)
            k = f"backbone.blocks.{at[int(i)]}.{rest}"
        state[k] = v
    fresh = grown.state_dict()
    for k, v in fresh.items():
        if k not in state:
            state[k] = torch.zeros_like(v) if k.endswith(ZEROED) else v
    grown.load_state_dict(state, strict=True)
    return grown.to(next(model.parameters()).device)
