"""A static, self-contained HTML of a recorded scene, with playback (no server left running).

viser records every message it would send to a browser (``get_scene_serializer``)
and bundles the recording with its client into one HTML file (``as_html``).
We draw a :class:`~minimotovla.viewer_scene.Recording` into a short-lived
server on 127.0.0.1, record frame 0, then for each later frame move the
scene to it and insert a sleep of ``1 / (fps * speed)``; the client plays the
timeline back in a loop, with play/pause, a time slider, a speed control and
a scene tree whose eye icons toggle each layer. The initial view is the
dataset camera's.

Sizes stay small: meshes are sent once (a frame only moves body nodes), the
serializer stores identical buffers once, camera images go as JPEG and
trails are decimated (``viewer_scene.TRAIL_MAX_POINTS``).
"""
from __future__ import annotations

import html as html_module
from pathlib import Path

from ..utils import atomic_write_text
from .meshes import ViewerError
from .recording import Recording
from .scene import SceneView, quiet


def export_html(rec: Recording, speed: float = 1.0, jpeg_quality: int = 75, dark_mode: bool = False,
                environment: str | None = None, caption: bool = True) -> str:
    """The recording as one self-contained HTML document (the viser client + the scene).

    ``speed`` scales the playback rate (``rec.fps``); ``environment`` is passed to
    :class:`SceneView` (None: plain lights; ``"city"``: viser's image-based lighting);
    ``caption`` overlays the title, the layers and what is missing (``rec.notes``)."""
    import viser

    if not isinstance(rec, Recording):
        raise ViewerError(f"export_html needs a Recording, got {type(rec).__name__}")
    if not speed > 0:
        raise ViewerError(f"speed must be > 0, got {speed}")
    with quiet():
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        view = SceneView(server.scene, rec, jpeg_quality=jpeg_quality, environment=environment)
        cam = view.camera_view()
        ic = server.initial_camera
        ic.position, ic.look_at, ic.up, ic.fov = cam["position"], cam["look_at"], cam["up"], cam["fov"]
        recorder = server.get_scene_serializer()  # snapshot of frame 0, then every update
        for t in range(1, rec.T):
            recorder.insert_sleep(1.0 / (rec.fps * speed))
            view.set_frame(t)
        recorder.insert_sleep(1.0 / (rec.fps * speed))
        doc = recorder.as_html(dark_mode=dark_mode)
    finally:
        with quiet():
            server.stop()
    return _with_caption(doc, rec) if caption else doc


def caption_html(rec: Recording) -> str:
    """One HTML paragraph: title, instruction, layers (with their colours), the result line (``info["result"]``)
    and what is missing."""
    esc = html_module.escape
    swatch = ('<span style="color:rgb({},{},{})">&#9679;</span> {}')
    layers = ", ".join(swatch.format(*layer.color, esc(name)) for name, layer in rec.layers.items()) or "none"
    lines = [f"<b>{esc(rec.title)}</b>"]
    if rec.info.get("instruction"):
        lines.append(f"<i>{esc(rec.info['instruction'])}</i>")
    lines.append(f"layers: {layers}")
    if rec.info.get("result"):                          # what the recording shows, in one line (e.g. an error)
        lines.append(esc(rec.info["result"]))
    lines += [f"missing: {esc(n)}" for n in rec.notes]
    return "<br>".join(lines)


def _with_caption(doc: str, rec: Recording) -> str:
    """The export with a small caption in the top-left corner (it lets clicks through)."""
    div = ('<div style="position:fixed;left:8px;top:8px;z-index:5;max-width:45%;padding:4px 8px;'
           'font:12px/1.35 sans-serif;color:#222;background:rgba(255,255,255,0.8);border-radius:4px;'
           f'pointer-events:none" data-minimotovla-caption>{caption_html(rec)}</div>')
    end = doc.rindex("</body>")
    return doc[:end] + div + doc[end:]


def save_html(rec: Recording, path, **kw) -> Path:
    """Write :func:`export_html` to ``path`` atomically; returns the path."""
    path = Path(path)
    if path.suffix.lower() not in (".html", ".htm"):
        raise ViewerError(f"export path must end in .html, got {path}")
    atomic_write_text(path, export_html(rec, **kw))
    return path


def show_inline(rec, height: int = 480, **kw):
    """An IPython HTML object showing the exported scene in an iframe (``srcdoc``):
    works in notebooks and under nbmake, and leaves no server running.

    ``rec`` is a Recording, or a path that ``open_path`` reads (its first episode)."""
    from IPython.display import HTML

    if not isinstance(rec, Recording):
        from .files import open_path

        rec = open_path(rec).recording()
    doc = html_module.escape(export_html(rec, **kw), quote=True)
    return HTML(f'<div style="border:1px solid #ddd"><iframe srcdoc="{doc}" width="100%" height="{int(height)}" '
                f'style="border:none;display:block" title="{html_module.escape(rec.title)}"></iframe></div>')
