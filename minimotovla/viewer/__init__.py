"""The 3D viewer: ``python -m minimotovla view PATH`` (viser, bound to 127.0.0.1).

- ``recording.py``  Recording: what is drawn for one episode, in the world frame
- ``scene.py``      SceneView: a Recording drawn into a viser scene
- ``meshes.py``     triangle meshes of MuJoCo's primitive geoms
- ``files.py``      open_path: what a path holds (episodes, lifted clouds, results)
- ``server.py``     the live server and the ``view`` command
- ``export.py``     a static, self-contained HTML page; inline in notebooks
- ``screenshot.py`` PNG screenshots of an export with headless Chromium (tests)

    from minimotovla.viewer import open_path, show_inline, serve
    show_inline(open_path("outputs/datasets/smoke/labeled/ep_00000.npz").recording())
"""
from .export import export_html, save_html, show_inline
from .files import Catalog, open_path
from .meshes import ViewerError
from .recording import COLORS, Layer, Recording
from .server import ViewerServer, serve

__all__ = ["export_html", "save_html", "show_inline", "Catalog", "open_path", "ViewerError", "COLORS", "Layer",
           "Recording", "ViewerServer", "serve"]
