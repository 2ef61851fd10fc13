"""``mono3r demo``: a local browser page to reconstruct photos (gradio; ``pip install 'mono3r[demo]'``).

Drop photos, pick the model and the pair graph, press *Reconstruct*: progress follows the
network and alignment stages, then the 3D result (GLB) shows in the page, with downloads for
the point cloud (PLY), the scene (GLB), the COLMAP model (zip), ``cameras.json`` and the
interactive ``viewer.html``. Runs on this machine only (``127.0.0.1`` unless ``--host``).
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

MODELS = ["mono3r-mini", "dust3r-mini"]
GRAPHS = ["complete", "swin-3", "logwin-3", "oneref-0"]


def run_reconstruction(photos: list[str], model: str, graph: str, min_conf: float | None, workdir: Path) -> dict:
    """Reconstruct ``photos`` into a fresh folder under ``workdir``; returns the summary text and
    the files to offer (``points``, ``glb``, ``colmap`` zip, ``cameras``, ``viewer``)."""
    from .io.export import export_all
    from .multiview import reconstruct

    if not photos or len(photos) < 2:
        raise ValueError("drop at least 2 photos of the same scene")
    t0 = time.perf_counter()
    scene = reconstruct(photos, checkpoint=model, graph=graph, min_conf=min_conf, progress=True)
    out = Path(tempfile.mkdtemp(prefix="run-", dir=workdir))
    files = export_all(scene, out)
    colmap_zip = shutil.make_archive(str(out / "colmap"), "zip", root_dir=files["colmap"])
    info = scene.info
    summary = (
        f"**{scene.num_views} views**, {info['pairs']} pairs ({info['graph']}), {scene.hw[1]}x{scene.hw[0]} px, "
        f"model: {info['model']}  \n"
        f"{100 * scene.mask.mean():.1f} % of the pixels above confidence {info['min_conf']:.3g}; "
        f"{time.perf_counter() - t0:.1f} s in all"
    )
    return {
        "summary": summary,
        "glb": str(files["glb"]),
        "downloads": [str(files["points"]), str(files["glb"]), colmap_zip, str(files["cameras"]), str(files["viewer"])],
    }


def build_app(workdir: Path):
    try:
        import gradio as gr
    except ImportError:
        raise ImportError("mono3r demo needs gradio: pip install 'mono3r[demo]'") from None

    def reconstruct_clicked(photos, model, graph, min_conf, progress=gr.Progress(track_tqdm=True)):  # noqa: B008
        try:
            threshold = float(min_conf) if float(min_conf) > 0 else None  # 0: automatic
            res = run_reconstruction([str(p) for p in photos or []], model, graph, threshold, workdir)
        except (ValueError, OSError, MemoryError) as e:
            raise gr.Error(str(e)) from None
        return res["summary"], res["glb"], res["downloads"]

    with gr.Blocks(title="mono3r") as app:
        gr.Markdown("# mono3r\nMonocular cues for geometric 3D reconstruction: drop photos of one scene.")
        with gr.Row():
            with gr.Column(scale=1):
                photos = gr.File(file_count="multiple", file_types=["image"], label="photos")
                model = gr.Dropdown(MODELS, value=MODELS[0], label="model", allow_custom_value=True)
                graph = gr.Dropdown(GRAPHS, value=GRAPHS[0], label="pair graph", allow_custom_value=True)
                min_conf = gr.Slider(
                    0.0, 10.0, value=0.0, step=0.1, label="confidence threshold (0: 3, or the median where lower)"
                )
                run = gr.Button("Reconstruct", variant="primary", elem_id="reconstruct")
            with gr.Column(scale=2):
                summary = gr.Markdown(elem_id="summary")
                view = gr.Model3D(label="3D result", elem_id="result3d", height=480)
                downloads = gr.File(label="downloads", file_count="multiple", elem_id="downloads")
        run.click(reconstruct_clicked, [photos, model, graph, min_conf], [summary, view, downloads])
    return app


def launch(host: str = "127.0.0.1", port: int = 7860, open_browser: bool = False) -> None:
    workdir = Path(tempfile.mkdtemp(prefix="mono3r-demo-"))
    try:
        build_app(workdir).launch(
            server_name=host, server_port=port, inbrowser=open_browser, allowed_paths=[str(workdir)], show_error=True
        )
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
