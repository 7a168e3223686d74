"""The synthetic scenes the training scripts render, by name (``--scene NAME``). Torch-free, so
``examples/ablate.py``'s parent process can list them.

Each scene is a set of ``lfx.synthetic.sample_scene`` options (``render``), its class names (segmentation)
and one line on what it is for. Every scene is camouflaged (one texture shared by all layers), so the
center view shows nothing of the objects and only the parallax between views does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["SEG_SCENES", "SOD_SCENES", "SceneSpec", "describe"]


@dataclass(frozen=True)
class SceneSpec:
    """``render``: ``sample_scene`` options; ``classes``: names of the classes (seg); ``doc``: what it is."""

    render: dict[str, Any] = field(default_factory=dict)
    classes: tuple[str, ...] = ("background", "salient object")
    doc: str = ""

    @property
    def num_types(self) -> int:
        return len(self.classes) - 1

    @property
    def scene_options(self) -> dict[str, Any]:
        """``render`` without ``num_types``: the options that shape a scene (the cache key's part)."""
        return {k: v for k, v in self.render.items() if k != "num_types"}


SEG_SCENES = {
    # the main job's scenes (its cache key and numbers predate the registry and are unchanged)
    "default": SceneSpec(
        {"num_types": 1, "background_disparity": (0.5, 1.0), "background_sign": 1.0, "disparity_gap": (2.5, 5.5)},
        ("background", "hidden object"),
        "the main job: one object class, background at 0.5-1 px/view, objects 2.5-5.5 px/view nearer"),
    # the harder set of issue #18: two object types with the same background, told apart by the depth band
    # they sit in (and by shape), so the model has to measure how far each object is, not only find it
    "bands": SceneSpec(
        {"num_types": 2, "background_disparity": (0.5, 1.0), "background_sign": 1.0,
         "type_gaps": ((1.5, 2.5), (4.5, 5.5))},
        ("background", "round, near", "elongated, nearer"),
        "two object types: round ones 1.5-2.5 px/view and elongated ones 4.5-5.5 px/view in front of the "
        "background (0.5-1 px/view)"),
}

SOD_SCENES = {
    "default": SceneSpec({}, doc="the renderer's default: background at 1-1.5 px/view of random sign, objects "
                                 "1.5-2.5 px/view nearer"),
    "strong": SceneSpec({"background_disparity": (0.5, 1.0), "background_sign": 1.0, "disparity_gap": (3.0, 4.5)},
                        doc="examples/wrap_camouflage.py's depth contrast: background at +0.5-1 px/view, objects "
                            "3-4.5 px/view nearer"),
}


def describe(scenes: dict[str, SceneSpec]) -> str:
    """One ``--help`` line per scene: its name, what it is and its exact ``sample_scene`` options."""
    lines = []
    for name, spec in scenes.items():
        opts = ", ".join(f"{k}={v}" for k, v in spec.render.items()) or "sample_scene's defaults"
        lines.append(f"    {name}: {spec.doc} ({opts})")
    return "\n".join(lines)
