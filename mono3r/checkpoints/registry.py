"""Checkpoints shipped inside the package, by name.

``mono3r-mini`` is the default model of every command and API that takes a checkpoint: all
parts (pairwise, monocular, refiner) trained from scratch on ``mono3r.data.synthetic`` scenes
(``docs/model_card.md``). ``dust3r-mini`` is its fair pairwise-only baseline: the same pairwise
pretraining, fine-tuned with the same budget without the monocular branch and refiner.
Wherever a checkpoint path is accepted, these names mean the shipped files.

The released DUSt3R and MoGe weights are accepted by Hugging Face repo id (``naver/...``,
``Ruicheng/...``) or by a short alias (:data:`HUB_ALIASES`). They are fetched with
``huggingface_hub`` into its cache (``HF_HUB_CACHE``; ``HF_HUB_OFFLINE=1`` uses the cache
only); without a network the error says what to download and where to put it.
"""

from __future__ import annotations

import re
from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
SHIPPED = {
    "mono3r-mini": "mono3r-mini.safetensors",
    "dust3r-mini": "dust3r-mini.safetensors",
}
DEFAULT_MODEL = "mono3r-mini"


# Short names of the released checkpoints on the Hugging Face hub.
HUB_ALIASES = {
    "dust3r-224-linear": "naver/DUSt3R_ViTLarge_BaseDecoder_224_linear",
    "dust3r-512-linear": "naver/DUSt3R_ViTLarge_BaseDecoder_512_linear",
    "dust3r-512-dpt": "naver/DUSt3R_ViTLarge_BaseDecoder_512_dpt",
    "moge-v1-vitl": "Ruicheng/moge-vitl",
    "moge-v2-vits-normal": "Ruicheng/moge-2-vits-normal",
    "moge-v2-vitb-normal": "Ruicheng/moge-2-vitb-normal",
    "moge-v2-vitl": "Ruicheng/moge-2-vitl",
    "moge-v2-vitl-normal": "Ruicheng/moge-2-vitl-normal",
}
_REPO_ID = re.compile(r"[A-Za-z0-9][\w.-]{0,95}/[A-Za-z0-9][\w.-]{0,95}")


def hub_files(repo_id: str) -> tuple[str, ...]:
    """The files a released repo holds the model in: MoGe's ``model.pt``, or the Hugging Face
    folder (``config.json`` + ``model.safetensors``) that DUSt3R's hub mixin writes."""
    return ("model.pt",) if repo_id.split("/")[1].lower().startswith("moge") else ("config.json", "model.safetensors")


def hub_repo(name) -> str | None:
    """The repo id ``name`` means (an alias or an ``owner/name`` id that is not a local path), else None."""
    if not isinstance(name, (str, Path)):
        return None
    name = str(name)
    if name in HUB_ALIASES:
        return HUB_ALIASES[name]
    if _REPO_ID.fullmatch(name) and not Path(name).exists():
        return name
    return None


def fetch_from_hub(repo_id: str) -> Path:
    """The local path of a released checkpoint: ``model.pt`` for MoGe, the snapshot folder for
    DUSt3R. Downloads into the Hugging Face cache where a network is allowed."""
    from .errors import CheckpointError

    files = hub_files(repo_id)
    try:
        from huggingface_hub import hf_hub_download
        from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError
    except ImportError:
        raise CheckpointError(
            repo_id, "loading by Hugging Face id needs huggingface_hub (pip install huggingface_hub)"
        ) from None
    try:
        paths = [Path(hf_hub_download(repo_id, f)) for f in files]
    except LocalEntryNotFoundError:
        from huggingface_hub import constants

        raise CheckpointError(
            repo_id,
            f"not in the Hugging Face cache ({constants.HF_HUB_CACHE}) and the hub cannot be reached"
            + (" (HF_HUB_OFFLINE is set)" if constants.HF_HUB_OFFLINE else "")
            + f". On a machine with a network run `hf download {repo_id} {' '.join(files)}` and copy the cache "
            f"here, or download {', '.join(files)} from https://huggingface.co/{repo_id} and pass "
            + ("the file" if len(files) == 1 else "their folder")
            + " as the checkpoint",
        ) from None
    except (HfHubHTTPError, OSError, ValueError) as e:
        raise CheckpointError(repo_id, f"could not fetch {', '.join(files)} from the hub: {str(e)[:200]}") from None
    return paths[0] if len(paths) == 1 else paths[0].parent


def resolve_hub(name):
    """A hub alias or repo id -> its local path (fetched); anything else (a path, a shipped
    name) unchanged. Run once where a command takes its checkpoint arguments."""
    repo = hub_repo(name)
    return fetch_from_hub(repo) if repo is not None else name


def is_shipped_name(path) -> bool:
    return isinstance(path, str) and path in SHIPPED


def resolve_checkpoint(path) -> Path:
    """A shipped model's name -> its file in the package; a hub alias or repo id -> the fetched
    file or folder (:func:`fetch_from_hub`); any other path unchanged."""
    if not is_shipped_name(path):
        repo = hub_repo(path)
        return fetch_from_hub(repo) if repo is not None else Path(path)
    file = WEIGHTS_DIR / SHIPPED[path]
    if not file.is_file():
        from .errors import CheckpointError

        raise CheckpointError(file, f"the shipped model {path!r} is missing from this installation (reinstall mono3r)")
    return file
