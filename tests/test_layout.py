"""The package's shape: no import cycles, no oversized module, one copy of the camera model."""
import ast
from pathlib import Path

import numpy as np

PKG = Path(__file__).resolve().parents[1] / "minimotovla"
MAX_LINES = 400


def module_name(path: Path) -> str:
    parts = path.relative_to(PKG.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict:
    return {module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def imports_of(path: Path, mods: dict) -> set:
    """Every package module that ``path`` imports, at the top or inside a function."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name in mods}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            subs = {f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in mods}
            if base in mods and len(subs) < len(node.names):   # names from the module itself (or its __init__)
                out.add(base)
            out |= subs
    out.discard(name)
    return out


def find_cycle(graph: dict) -> list | None:
    """A cycle of the directed graph as a list of nodes, or None (depth-first search, three colours)."""
    colour, stack = dict.fromkeys(graph, 0), []

    def visit(u):
        colour[u] = 1
        stack.append(u)
        for v in sorted(graph[u]):
            if colour[v] == 1:
                return stack[stack.index(v):] + [v]
            if colour[v] == 0 and (cyc := visit(v)):
                return cyc
        colour[u] = 2
        stack.pop()
        return None

    for u in sorted(graph):
        if colour[u] == 0 and (cyc := visit(u)):
            return cyc
    return None


def test_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_import_graph_has_no_cycle():
    mods = modules()
    graph = {m: imports_of(p, mods) for m, p in mods.items()}
    assert graph["minimotovla.lifting.metrics"] >= {"minimotovla.lifting.pipeline"}  # the walker sees imports
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_no_module_is_oversized():
    sizes = {m: len(p.read_text().splitlines()) for m, p in modules().items()}
    big = {m: n for m, n in sizes.items() if n > MAX_LINES}
    assert not big, f"modules over {MAX_LINES} lines (split them by idea): {big}"


def test_world_projection_agrees_with_the_lifting_camera_model():
    """Random world points projected by the simulator, lifted back with the lifting's unproject,
    and a third way: MuJoCo's own camera pose and field of view, written out here."""
    from minimotovla.geometry import transform_points, unproject
    from minimotovla.sim import build_world
    from minimotovla.sim.scene import CAMERA_NAME

    world = build_world(0, image_size=(120, 160))
    rng = np.random.default_rng(0)
    cam_pos = world.T_world_cam[:3, 3]
    pts = cam_pos + rng.normal(0, 0.2, (50, 3)) + world.T_world_cam[:3, 2] * 1.0   # in front of the camera
    uv, z = world.project(pts)
    back = transform_points(world.T_world_cam, unproject(uv, z, world.K))
    np.testing.assert_allclose(back, pts, atol=1e-9)
    cid = world.model.camera(CAMERA_NAME).id                        # MuJoCo camera: x right, y up, looks along -z
    R = world.data.cam_xmat[cid].reshape(3, 3)
    d = (pts - world.data.cam_xpos[cid]) @ R                         # (N, 3) in MuJoCo's camera axes
    f = 0.5 * 120 / np.tan(0.5 * np.radians(world.model.cam_fovy[cid]))
    uv_mj = np.stack([(160 - 1) / 2 + f * d[:, 0] / -d[:, 2], (120 - 1) / 2 - f * d[:, 1] / -d[:, 2]], 1)
    np.testing.assert_allclose(uv, uv_mj, atol=1e-9)
    np.testing.assert_allclose(z, -d[:, 2], atol=1e-12)
