"""Synthetic stereo data of glass objects in the TOD layout (``mvpvnet-synth``).

``generate(out, objects, textures, poses, frames, scale=0.25, seed=0, ...)`` writes the dataset;
``make_object(name)`` gives the procedural glass model of a TOD object; ``render_stereo_frame``
renders one frame in memory. ``generate(..., model="my_object.stl")`` renders a mesh of one's own
(:func:`load_object`); ``rig="trinocular"`` adds a third camera above the left one; ``scene="tod"`` (or a
:class:`SceneOptions`) renders TOD-like capture scenes (walls, board with tags, lamp, clutter, camera effects).
"""
from .generate import (RIGS, TOD_CAMERA, ExtraView, GenerateReport, StereoFrame, frame_files, generate, render_stereo_frame,
                       rig_camera, rig_transforms)
from .capture import SCENE_PARTS, SCENES, SceneOptions, scene_options
from .objects import MATERIALS, SYMMETRIES, ObjectSource, SynthObject, load_object, make_object, surface_points
from .scenes import TEXTURE_NAMES

__all__ = ["generate", "GenerateReport", "render_stereo_frame", "StereoFrame", "frame_files", "rig_camera",
           "TOD_CAMERA", "make_object", "SynthObject", "surface_points", "TEXTURE_NAMES", "ObjectSource", "load_object", "SYMMETRIES", "MATERIALS",
           "RIGS", "rig_transforms", "ExtraView", "SceneOptions", "SCENES", "SCENE_PARTS", "scene_options"]
