"""The thesis's systems and their names, defined once.

A *system* says how a network is run: ``mono`` (a views=1 net on the left image, one-view PnP),
``parallel`` (the same views=1 net on left and right, then the joint stereo PnP) or ``stereo`` (a
views=2 net on the stacked pair, then the joint PnP). The config key ``system`` (what is trained) and
``Predictor(mode=...)`` (how weights are run) take these same values.

Labels: the thesis names a model by its system and backbone depth, e.g. ``Mono`` (ResNet18 mono),
``Pr-18``, ``St-18``, ``St-34``; :func:`system_name` gives the long form (``Parallel-18``).
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["System", "SYSTEMS", "MULTI_VIEW_SYSTEMS", "SYSTEM_LABELS", "THESIS_MODELS", "THESIS_LABELS",
           "system", "require_system", "system_label", "system_name", "network_variant", "overlay_label", "network_views",
           "image_views", "systems_for", "default_system"]


@dataclass(frozen=True)
class System:
    """One row of the table: name, thesis label prefix, long name, views into the network per
    forward item, camera views solved by PnP, and the legend used in overlay pictures."""
    name: str
    prefix: str
    long_name: str
    network_views: int
    image_views: int
    overlay_label: str


_TABLE = (
    System("mono", "Mono", "Mono", 1, 1, "Mono"),
    System("parallel", "Pr", "Parallel", 1, 2, "Pr-18"),
    System("stereo", "St", "Stereo", 2, 2, "Stereo"),
)
_BY_NAME = {s.name: s for s in _TABLE}

SYSTEMS: tuple[str, ...] = tuple(s.name for s in _TABLE)  # allowed values of `system` and `mode`
MULTI_VIEW_SYSTEMS: tuple[str, ...] = tuple(s.name for s in _TABLE if s.image_views == 2)


def system(name: str) -> System:
    """The table row of ``name``; KeyError for an unknown system."""
    return _BY_NAME[name]


def require_system(value, what: str = "system") -> str:
    """``value`` when it is a system, else ValueError "<what> must be mono, parallel or stereo, got ..."."""
    if value not in _BY_NAME:
        allowed = ", ".join(SYSTEMS[:-1]) + " or " + SYSTEMS[-1]
        raise ValueError(f"{what} must be {allowed}, got {value!r}")
    return value


def _depth(backbone: str) -> str:
    return backbone.replace("resnet", "")


def system_label(mode: str, backbone: str = "resnet18") -> str:
    """Thesis name of a system: Mono, Pr-18, St-18, St-34 (Mono-34 / Pr-34 for a ResNet34 mono net)."""
    depth = _depth(backbone)
    if mode == "mono":
        return "Mono" if depth == "18" else f"Mono-{depth}"
    row = _BY_NAME.get(mode)
    return (row.prefix if row is not None else mode) + f"-{depth}"


def network_variant(model_config: dict | None) -> str:
    """Suffix naming a network that is not the thesis's: ``"/cpu"`` for the CPU-sized variant (width < 1 or
    output stride 16), ``""`` otherwise. Every table names the variant, e.g. ``Pr-18/cpu``."""
    cfg = model_config or {}
    return "/cpu" if (float(cfg.get("width", 1.0)) != 1.0 or int(cfg.get("output_stride", 8)) != 8
                      or int(cfg.get("head_stride", 1)) != 1) else ""


def system_name(mode: str, backbone: str = "resnet18") -> str:
    """Long name of a system: Mono-18, Parallel-18, Stereo-18, Stereo-34."""
    return f"{system(mode).long_name}-{_depth(backbone)}"


def overlay_label(mode: str | None, default: str = "multi-view") -> str:
    """Legend of a multi-view system in the overlay pictures ("Pr-18", "Stereo"); ``default`` otherwise."""
    row = _BY_NAME.get(mode) if mode is not None else None
    return row.overlay_label if row is not None and row.image_views == 2 else default


def network_views(mode: str) -> int:
    """Views stacked into one network input: 2 for stereo, 1 otherwise."""
    return system(mode).network_views


def image_views(mode: str) -> int:
    """Camera views a prediction uses (1 for mono, 2 otherwise)."""
    return system(mode).image_views


def systems_for(views: int) -> tuple[str, ...]:
    """Systems a network of ``views`` inputs can run as."""
    wanted = 1 if views == 1 else 2
    return tuple(s.name for s in _TABLE if s.network_views == wanted)


def default_system(views: int) -> str:
    """How a network of ``views`` inputs runs unless told otherwise: stereo for views=2, else mono."""
    return "stereo" if views == 2 else "mono"


# the default (ResNet18) label of each system
SYSTEM_LABELS: dict[str, str] = {s: system_label(s) for s in SYSTEMS}
# the models whose results the thesis publishes (thesis Tables 4.53-4.54), and their labels
THESIS_MODELS: tuple[tuple[str, str], ...] = (("mono", "resnet18"), ("parallel", "resnet18"),
                                              ("stereo", "resnet18"), ("stereo", "resnet34"))
THESIS_LABELS: tuple[str, ...] = tuple(system_label(m, b) for m, b in THESIS_MODELS)
