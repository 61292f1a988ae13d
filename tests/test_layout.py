"""The package layout: the import graph (no circle, no import from a lower layer to a higher one), one table
of system names, the checkpoint's image-rescale and detection-prior rules, and the two table layouts agree on
the numbers."""
import ast
from pathlib import Path

import numpy as np
import pytest

from mvpvnet import checkpoint as ckpt
from mvpvnet import systems
from mvpvnet.eval.scoring import Summary
from mvpvnet.eval.tables import average_row, object_table, summary_markdown, system_tables


def test_system_table():
    from mvpvnet.predict.predictor import MODES
    assert systems.SYSTEMS == MODES == ("mono", "parallel", "stereo")
    assert [systems.system_label(m, b) for m, b in systems.THESIS_MODELS] == ["Mono", "Pr-18", "St-18", "St-34"]
    assert systems.system_label("mono", "resnet34") == "Mono-34" and systems.system_label("parallel", "resnet34") == "Pr-34"
    assert systems.system_name("parallel") == "Parallel-18" and systems.system_name("stereo", "resnet34") == "Stereo-34"
    assert systems.overlay_label("parallel") == "Pr-18" and systems.overlay_label("stereo") == "Stereo"
    assert systems.overlay_label(None) == systems.overlay_label("mono") == "multi-view"
    assert [systems.network_views(m) for m in systems.SYSTEMS] == [1, 1, 2]
    assert [systems.image_views(m) for m in systems.SYSTEMS] == [1, 2, 2]
    assert systems.MULTI_VIEW_SYSTEMS == ("parallel", "stereo")
    with pytest.raises(ValueError, match="mode must be mono, parallel or stereo"):
        systems.require_system("quad", "mode")


def test_dead_config_keys_are_gone():
    from mvpvnet.config import SCHEMA, ConfigError, apply_overrides, default_config
    assert "eval.modes" not in SCHEMA and "eval.diameter" not in SCHEMA
    with pytest.raises(ConfigError, match="eval.modes"):
        apply_overrides(default_config(), ["eval.modes=[mono]"])


def test_min_mask_pixels_and_image_scale_rules():
    assert ckpt.min_mask_pixels({"min_mask_pixels": 77}) == 77
    assert ckpt.min_mask_pixels({"min_mask_pixels": 0}) is None and ckpt.min_mask_pixels({}) is None
    assert ckpt.image_scale({}) == 1.0 and ckpt.image_scale({"image_scale": 0.5}) == 0.5
    assert ckpt.image_scale({"image_scale": 0.5}, 2.0) == 2.0
    r = ckpt.ImageRescale.of((48, 64, 3), 0.5)
    assert r.size == (24, 32) and r.factors == (0.5, 0.5)
    assert ckpt.ImageRescale.of((4, 6), 1.0).size == (4, 6) and ckpt.ImageRescale.of((4, 6), 0.5).size == (8, 8)
    uv = np.array([[10.0, 20.0], [0.0, 47.0]])
    assert np.allclose(r.stored_px(r.network_px(uv)), uv)
    img = np.zeros((48, 64, 3), np.uint8)
    assert r.image(img).shape == (24, 32, 3) and ckpt.ImageRescale.of(img.shape, 1.0).image(img) is img
    mask = np.zeros((24, 32), bool)
    assert r.stored_mask(mask).shape == (48, 64) and r.mask(np.zeros((48, 64), bool)).shape == (24, 32)


def _summary(auc, n_failed=0, right=0.9):
    return Summary(n=10, n_failed=n_failed, p2d=0.5, add_s=0.4, lt_2cm=0.3, cm5_deg5=0.2, mae_m=0.05, auc=auc,
                   mask_ap70_left=0.8, mask_ap70_right=right)


def test_both_table_layouts_share_rows_and_average():
    per = {3: _summary(0.5, n_failed=2), 1: _summary(float("nan"))}
    avg = average_row(per)
    assert avg["auc"] == 0.5 and avg["n"] == 20 and avg["n_failed"] == 2  # NaN rows left out, counts summed
    report = object_table("mug_0", "Pr-18", per)
    console = system_tables({"parallel": per}, "mug_0")
    for md in (report, console):
        rows = [ln for ln in md.splitlines() if ln.startswith("| T") or ln.startswith("| Average")]
        assert [r.split(" | ")[6] for r in rows] in (["-", "0.500", "0.500"], ["0.500", "-", "0.500"])
    assert console.splitlines()[0] == "Pr-18 on mug_0" and "| T3* |" in console and "| T1 |" in console
    assert "T3: 2 of 10" in console and "texture 3 had 2/10 failed samples (20.0%)" in report
    mono = system_tables({"mono": {1: _summary(0.5, right=None)}}, "mug_0")
    assert "| AP |" in mono and "APR" not in mono
    md = summary_markdown({"parallel": per}, "mug_0")
    assert "| Pr-18 (published) | 74.1 | 58 | 25.5 |" in md and "| Pr-18 (this run) | 50.0 | 30.0 | 50.0 |" in md


# ------------------------------------------------------------------------------------------ import graph
PACKAGE = Path(__file__).resolve().parents[1] / "python" / "mvpvnet"
# the rooms of the package from the bottom up: a module may import from its own room or from a lower layer
LAYERS = (
    ("mvpvnet.lazy", "mvpvnet.systems", "mvpvnet.geometry", "mvpvnet.io", "mvpvnet._mvpnp"),
    ("mvpvnet.devices", "mvpvnet.config", "mvpvnet.keypoints", "mvpvnet.viz"),
    ("mvpvnet.data", "mvpvnet.pnp", "mvpvnet.nets", "mvpvnet.voting"),
    ("mvpvnet.checkpoint",),
    ("mvpvnet.predict",),
    ("mvpvnet.eval",),
    ("mvpvnet.train",),
    ("mvpvnet.demo", "mvpvnet.cli", "mvpvnet"),
)


def _module_name(path: Path) -> tuple[str, bool]:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    init = parts[-1] == "__init__"
    return ".".join(parts[:-1] if init else parts), init


def _is_module(name: str) -> bool:
    p = PACKAGE.parent / name.replace(".", "/")
    return p.with_suffix(".py").is_file() or p.is_dir() or name == "mvpvnet._mvpnp"


def import_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports, at module level or inside functions."""
    graph = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        name, init = _module_name(path)
        base = name.split(".") if init else name.split(".")[:-1]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom):
                stem = base[:len(base) - node.level + 1] if node.level else []
                module = ".".join(stem + ([node.module] if node.module else [])) if node.level else node.module
                if not module or not module.startswith("mvpvnet"):
                    continue
                for alias in node.names:  # `from . import x` imports the module x
                    sub = f"{module}.{alias.name}"
                    targets.add(sub if _is_module(sub) else module)
            elif isinstance(node, ast.Import):
                targets |= {a.name for a in node.names if a.name.startswith("mvpvnet")}
        graph[name] = targets - {name}
    return graph


def _room(module: str) -> tuple[int, str]:
    best = max((r for layer in LAYERS for r in layer if module == r or module.startswith(r + ".")), key=len)
    return next(i for i, layer in enumerate(LAYERS) if best in layer), best


def _cycles(graph: dict) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_import_graph_has_no_circle_and_no_upward_import():
    graph = import_graph()
    assert len(graph) > 40 and "mvpvnet.predict.validity" in graph["mvpvnet.predict.predictor"]
    assert _cycles(graph) == []
    upward = []
    for a, targets in graph.items():
        (la, ra) = _room(a)
        for b in targets:
            lb, rb = _room(b)
            if rb != ra and lb >= la:
                upward.append(f"{a} -> {b}")
    assert upward == []


def test_the_graph_check_finds_circles_and_upward_imports():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _room("mvpvnet.voting.ransac") == (2, "mvpvnet.voting") and _room("mvpvnet.predict") == (4, "mvpvnet.predict")
    assert _room("mvpvnet.eval.run")[0] > _room("mvpvnet.predict.predictor")[0]


def test_no_module_is_long_and_no_package_has_many_top_level_modules():
    long = [str(p.relative_to(PACKAGE)) for p in PACKAGE.rglob("*.py") if len(p.read_text().splitlines()) > 460]
    assert long == []
    assert len(list(PACKAGE.glob("*.py"))) <= 14


if __name__ == "__main__":  # print the graph by layer
    g = import_graph()
    for m in sorted(g, key=lambda m: (_room(m), m)):
        print(f"{_room(m)[0]} {m} -> {' '.join(sorted(g[m]))}")
