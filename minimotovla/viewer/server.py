"""The 3D viewer of minimotovla: ``python -m minimotovla view PATH`` and its Python API.

It shows an episode's MuJoCo scene (table, objects, arm: primitive geoms as
meshes posed per frame from the recorded body poses), the dataset camera as a
frustum with the current RGB frame, the world and end-effector frames, and
layers over time: ground-truth and lifted point clouds (with fading trails),
a model's predicted future point-cloud chunk and its predicted end-effector
path. Controls: timeline slider, play/pause, speed, a toggle per layer,
episode and model dropdowns, and a button that resets the camera to the
dataset camera's viewpoint.

The pieces, one file each::

    meshes.py       meshes of primitive geoms (rotations: ../geometry.py)
    recording.py    Recording: what is drawn, in the world frame
    scene.py        SceneView: drawing a Recording into a viser scene
    files.py        open_path: episodes, lifted datasets, result folders (format: ../datasets/results.py)
    server.py       this file: the live server (ViewerServer, serve) and the `view` command
    export.py       static self-contained HTML with playback; show_inline for notebooks
    screenshot.py   a PNG of an exported scene from headless Chromium

Quick use::

    from minimotovla.viewer import Recording, open_path, serve, show_inline, save_html
    rec = open_path("outputs/datasets/smoke/labeled/ep_00000.npz").recording()
    show_inline(rec)                      # notebooks: no server left running
    v = serve(rec); print(v.url); v.stop()  # live viewer on 127.0.0.1, a free port
"""
from __future__ import annotations

import ipaddress
import signal
import socket
import threading
import time
from pathlib import Path

from ..datasets.results import ResultsError, load_predictions, save_predictions  # noqa: F401 (public API)
from ..utils import check_writable_file, cut
from .files import Catalog, open_path
from .meshes import ViewerError
from .recording import COLORS, Layer, Recording  # noqa: F401 (public API)
from .scene import SceneView, quiet

SPEEDS = ("0.25x", "0.5x", "1x", "2x", "4x")


def check_host(host: str) -> str:
    """``host`` if it is a unicast IP address (or 0.0.0.0 / :: for all of this machine's) or ``localhost``
    (no name lookup, so a bad one cannot hang); a multicast or broadcast address is refused."""
    if host == "localhost":
        return host
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ViewerError(f"--host must be an IP address (127.0.0.1, ::1, 0.0.0.0) or localhost, got {cut(repr(host))}") from None
    if ip.is_multicast or ip == ipaddress.IPv4Address("255.255.255.255"):
        raise ViewerError(f"--host must be a unicast address (127.0.0.1, ::1, 0.0.0.0), got the "
                          f"{'multicast' if ip.is_multicast else 'broadcast'} address {host}")
    return host


def check_port(host: str, port: int) -> None:
    """Raise a clear ViewerError if ``port`` cannot be bound on ``host`` (0: any free port)."""
    check_host(host)
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ViewerError(f"--port must be in 0..65535 (0: a free port), got {port}")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:  # port 0 too: is the address ours?
        try:
            s.bind((host, int(port)))
        except OSError as exc:
            raise ViewerError(f"port {port} on {host} is in use or not allowed ({exc.strerror}); "
                              "pick another with --port, or leave it out for a free one") from exc


class ViewerServer:
    """The live viewer of a :class:`Catalog` (or a single :class:`Recording`).

    ``ViewerServer(open_path(p))`` starts a viser server on ``host:port`` (port 0:
    a free one) in background threads; :attr:`url` is the page; :meth:`stop` ends
    every thread it started (also on ``with ViewerServer(...) as v:`` exit)."""

    def __init__(self, source, host: str = "127.0.0.1", port: int = 0, episode: str | None = None,
                 group: str | None = None, play: bool = True):
        import viser

        self.catalog = source if isinstance(source, Catalog) else None
        self._single = source if isinstance(source, Recording) else None
        if self.catalog is None and self._single is None:
            raise ViewerError(f"ViewerServer needs a Catalog (open_path) or a Recording, got {type(source).__name__}")
        check_port(host, port)
        with quiet():
            self.server = viser.ViserServer(host=host, port=int(port), label="minimotovla", verbose=False)
        if port and self.server.get_port() != int(port):  # viser moves to the next port silently
            self.stop()
            raise ViewerError(f"port {port} on {host} is in use; pick another with --port")
        self.host, self.port = host, self.server.get_port()
        self.view: SceneView | None = None
        self._lock, self._stop, self._selecting = threading.RLock(), threading.Event(), False
        try:
            self._build_gui(play, episode, group)
            self.show(episode, group)
        except Exception:
            self.stop()  # e.g. an unknown --episode/--model: leave no server behind
            raise
        self._thread = threading.Thread(target=self._play_loop, name="minimotovla-viewer-play", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host  # an IPv6 address in a URL is bracketed
        return f"http://{host}:{self.port}"

    # ---------------------------------------------------------------- GUI
    def _build_gui(self, play: bool, episode: str | None, group: str | None) -> None:
        gui, cat = self.server.gui, self.catalog
        self._info = gui.add_markdown("")
        self._group = self._episode = None
        if cat is not None:
            group = cat.groups[0] if group is None else group
            if group not in cat.entries:
                raise ViewerError(f"no {cat.group_label} {group!r} in {cat.root}; have {cat.groups}")
            if len(cat.groups) > 1 or cat.kind == "results":
                self._group = gui.add_dropdown(cat.group_label, cat.groups, initial_value=group)
                self._group.on_update(lambda _: self._on_select(group_changed=True))
            eps = cat.episodes(group)
            self._episode = gui.add_dropdown("episode", eps, initial_value=episode if episode in eps else eps[0])
            self._episode.on_update(lambda _: self._on_select())
        self._frame = gui.add_slider("frame", min=0, max=1, step=1, initial_value=0)
        self._frame.on_update(lambda ev: self._set_frame(int(ev.target.value)))
        self._playing = gui.add_checkbox("play", play)
        self._speed = gui.add_dropdown("speed", SPEEDS, initial_value="1x")
        gui.add_button("reset camera").on_click(lambda _: self.reset_camera())
        self._layers = gui.add_folder("layers")
        self._toggles: dict = {}

    def _on_select(self, group_changed: bool = False) -> None:
        if self._selecting:  # our own change of the episode dropdown below
            return
        group = self._group.value if self._group is not None else None
        if group_changed:  # keep the episode if the new model has it
            eps = self.catalog.episodes(group)
            self._selecting = True
            try:
                self._episode.options = eps
                self._episode.value = self._episode.value if self._episode.value in eps else eps[0]
            finally:
                self._selecting = False
        self.show(self._episode.value, group)

    def show(self, episode: str | None = None, group: str | None = None) -> Recording:
        """Load and draw one episode (of ``group``: a model or dataset)."""
        rec = self._single if self._single is not None else self.catalog.recording(episode, group)
        with self._lock:
            if self.view is not None:
                self.view.remove()
            self.view = SceneView(self.server.scene, rec)
            self._frame.max, self._frame.value = max(rec.T - 1, 1), 0
            self._set_frame(0)
            self._rebuild_toggles()
            self._info.content = _info_markdown(rec)
        self.reset_camera()
        return rec

    def _rebuild_toggles(self) -> None:
        for handle in self._toggles.values():
            handle.remove()
        self._toggles = {}
        with self._layers:
            for group in self.view.groups:
                if not self.view.groups[group]:
                    continue
                box = self.server.gui.add_checkbox(group, True)
                box.on_update(lambda ev, g=group: self.view.set_visible(g, ev.target.value))
                self._toggles[group] = box

    def _set_frame(self, t: int) -> None:
        with self._lock:
            if self.view is not None and t != self.view.t:
                with self.server.atomic():  # the browser applies poses and points of a frame together
                    self.view.set_frame(t)

    def _play_loop(self) -> None:
        while not self._stop.is_set():
            rec = self.view.rec if self.view is not None else None
            fps = (rec.fps if rec is not None else 5.0) * float(self._speed.value[:-1])
            if self._stop.wait(1.0 / max(fps, 1e-3)):
                break
            if self._playing.value and rec is not None and rec.T > 1:
                with self._lock:
                    self._frame.value = (int(self._frame.value) + 1) % rec.T

    def reset_camera(self) -> None:
        """Put every browser's camera (and the initial camera) at the dataset camera's viewpoint."""
        if self.view is None:
            return
        v = self.view.camera_view()
        ic = self.server.initial_camera
        ic.position, ic.look_at, ic.up, ic.fov = v["position"], v["look_at"], v["up"], v["fov"]
        for client in self.server.get_clients().values():
            with client.atomic():
                client.camera.position = v["position"]
                client.camera.look_at = v["look_at"]
                client.camera.up_direction = v["up"]
                client.camera.fov = v["fov"]

    # ------------------------------------------------------------ lifecycle
    def node_names(self) -> list:
        """Names of the scene nodes the server holds (what a browser will be sent)."""
        return sorted(self.server.scene._handle_from_node_name)  # viser keeps no public listing

    def stop(self) -> None:
        """Stop playback and the server (idempotent)."""
        self._stop.set()
        thread = getattr(self, "_thread", None)
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5)
        if getattr(self, "server", None) is not None:
            with quiet():
                self.server.stop()
            self.server = None

    def wait(self) -> None:
        """Block until Ctrl-C (or SIGTERM), then stop. The signal only sets a flag, read between two short
        sleeps: it never interrupts the playback thread's locks (``interrupts.py``)."""
        asked = []
        main = threading.current_thread() is threading.main_thread()
        before = {s: signal.signal(s, lambda signum, frame: asked.append(signum))   # even if the parent ignored it
                  for s in (signal.SIGINT, signal.SIGTERM)} if main else {}
        try:
            while not asked and not self._stop.is_set():
                time.sleep(0.2)
            self.stop()
        finally:
            for s, handler in before.items():
                signal.signal(s, handler)

    def __enter__(self) -> ViewerServer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _info_markdown(rec: Recording) -> str:
    lines = [f"**{rec.title}**"]
    if rec.info:
        lines.append(f"_{rec.info.get('instruction', '')}_ - {rec.info.get('embodiment', '')}, "
                     f"seed {rec.info.get('seed', '?')}, success {rec.info.get('success', '?')}")
    lines.append("Layers: " + (", ".join(rec.layers) or "none"))
    lines += [f"- missing: {n}" for n in rec.notes]
    return "\n\n".join(lines)


def serve(source, host: str = "127.0.0.1", port: int = 0, **kw) -> ViewerServer:
    """Start the live viewer on a path, a Catalog or a Recording; returns immediately
    (call ``.stop()``; in a notebook prefer :func:`minimotovla.viewer_export.show_inline`)."""
    if isinstance(source, (str, Path)):
        source = open_path(source)
    return ViewerServer(source, host=host, port=port, **kw)


# -------------------------------------------------------------- the command
def add_arguments(parser) -> None:
    parser.add_argument("path", help="an episode .npz, an episode dataset, a lifted dataset or a result folder")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default 127.0.0.1; 0.0.0.0 exposes the viewer to your network)")
    parser.add_argument("--port", type=int, default=0, help="port (default: a free one)")
    parser.add_argument("--episode", default=None, help="episode file name to open first (default: the first)")
    parser.add_argument("--model", default=None, help="model (result folders) or dataset to open first")
    parser.add_argument("--export", default=None, metavar="HTML",
                        help="write a static self-contained HTML of the episode instead of serving")
    parser.add_argument("--force", action="store_true",
                        help="--export may replace a file of the project's own data "
                             "(a checkpoint, episode or manifest); never an input")


def main(args) -> int:
    """Bad input (ViewerError, EpisodeError, ... all ValueErrors) is reported by ``__main__``."""
    if args.export:
        check_writable_file(args.export, "--export", inputs=[args.path], force=args.force)
    else:
        check_port(args.host, args.port)  # before loading anything
    cat = open_path(args.path)
    if args.export:
        from .export import save_html

        out = save_html(cat.recording(args.episode, args.model), args.export)
        print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
        return 0
    signal.signal(signal.SIGINT, signal.default_int_handler)  # a Python started with Ctrl-C ignored keeps ignoring it
    viewer = ViewerServer(cat, host=args.host, port=args.port, episode=args.episode, group=args.model)
    try:                                     # a Ctrl-C before wait() is reached stops the server too
        if args.host not in ("127.0.0.1", "localhost", "::1"):
            print(f"note: bound to {args.host}: anyone on your network can open the viewer")
        print(f"minimotovla viewer ({cat.kind}: {cat.root}) at {viewer.url}  (Ctrl-C to stop)", flush=True)
        for note in viewer.view.rec.notes:
            print(f"  missing: {note}")
        viewer.wait()
    except KeyboardInterrupt:
        viewer.stop()
    print("viewer stopped", flush=True)
    return 0
