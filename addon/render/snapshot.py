"""The bpy boundary: Blender state -> SceneDesc (numbers and arrays only)."""
from __future__ import annotations

import numpy as np

from .. import readback, tf
from ..errors import FabricaError
from .desc import RenderSettings, SceneDesc, View, VolumeItem
from . import effect as effects


def render_settings(scene, viewport=False) -> RenderSettings:
    s = scene.fabrica
    return RenderSettings(
        samples_per_voxel=s.viewport_samples_per_voxel if viewport else s.samples_per_voxel,
        jitter=s.jitter, early_termination=s.early_termination,
        empty_space_skipping=s.empty_space_skipping, ambient=s.ambient, diffuse=s.diffuse,
        specular=s.specular, shininess=s.shininess, depth_opacity=s.depth_opacity, gradients=s.gradients,
        seed=int(scene.frame_current), working_space=working_space())


def working_space() -> str:
    """The scene's working colour space (Blender 5: Linear Rec.709 by default, Linear Rec.2020, ACEScg)."""
    import bpy
    cs = getattr(bpy.data, "colorspace", None)
    return str(getattr(cs, "working_space", "") or "Linear Rec.709")


def _effect_settings(owner, scope="volume"):
    out = {}
    for eff in effects.ALL:
        if eff.INTERNAL or eff.SCOPE != scope:
            continue
        st = getattr(owner, eff.NAME, None)
        if st is not None and eff.enabled(st):
            out[eff.NAME] = eff.plain(st)
    return out


def _mode_params(fs):
    """The non-DVR mode parameters as plain numbers (see render/modes.py)."""
    rot = None
    sph = fs.sphere_object
    if sph is not None:
        rot = [list(r) for r in sph.matrix_world.to_3x3().normalized()]
    return {"colormap": bool(fs.mip_colormap), "lmip_threshold": float(fs.lmip_threshold),
            "mida_gamma": float(fs.mida_gamma), "demip_weight": float(fs.demip_weight),
            "demip_material_threshold": float(fs.demip_material_threshold),
            "sphere_weight": float(fs.sphere_weight), "sphere_front": tuple(map(float, fs.sphere_front)),
            "sphere_back": tuple(map(float, fs.sphere_back)), "sphere_rotation": rot,
            "legend": bool(fs.sphere_legend), "legend_corner": str(fs.sphere_legend_corner),
            "legend_size": float(fs.sphere_legend_size)}


def label_style(fs) -> dict:
    """The volume's label list as the core's plain label style (render/labels.py)."""
    color, hidden = {}, []
    for lab in fs.labels:
        if not lab.visible:
            hidden.append(int(lab.label_id))
        if lab.use_color and lab.color_weight > 0:
            color[int(lab.label_id)] = (*map(float, lab.color), float(lab.color_weight))
    return {"color": color, "hidden": hidden}


def volume_items(depsgraph, problems=None):
    """The volumes Fabrica draws. ``problems`` (a list) collects, per volume that could not be read (a missing
    or corrupt file), a message naming it and why: that volume is skipped, the rest of the frame renders.
    Foreign volumes (no Fabrica metadata: smoke caches, other tools' VDBs) are drawn only when turned on."""
    items = []
    # scene-scope effects (VOM) are also given to every item: its ray march compiles their pass-1 part
    scene_fx = _effect_settings(depsgraph.scene.fabrica, "scene")
    for inst in depsgraph.object_instances:
        obj = inst.object
        if obj.type != "VOLUME":
            continue
        vol = obj.data
        fs = getattr(vol, "fabrica", None)
        if fs is None or not readback.renders(vol):
            continue
        try:  # packed data, the frame's file of a sequence, or the path (readback.data_file)
            va = readback.read_volume(vol, depsgraph.scene.frame_current)
        except FabricaError as e:
            if problems is None:
                raise
            problems.append(f"'{obj.name}' not drawn: {e}")
            continue
        if va is None:
            continue  # an image sequence with no file at this frame (Clip mode): nothing to draw
        ramp = tf.find_ramp(vol)
        lut = tf.lut_from_ramp(ramp) if ramp is not None else tf.lut_from_stops(tf.PRESETS["LINEAR_GREY"][4])
        lo = fs.window_center - 0.5 * fs.window_width
        hi = fs.window_center + 0.5 * fs.window_width
        m = np.array(inst.matrix_world, dtype=np.float64) @ va.grid_affine
        if not np.isfinite(m).all() or abs(np.linalg.det(m[:3, :3])) < 1e-30:
            continue  # scaled to nothing (or not finite): there is nothing to draw
        items.append(VolumeItem(key=va.key, array=va.array, index_to_world=m, lut=lut, window=(lo, hi),
                                opacity_scale=fs.opacity_scale, shading=fs.shading, mode=fs.mode,
                                name=obj.name, labels=va.labels, effects={**_effect_settings(fs), **scene_fx},
                                mode_params=_mode_params(fs), index_to_mm=va.grid_affine,
                                opacity_reference=float(fs.opacity_reference),
                                label_style=label_style(fs) if va.labels is not None else {},
                                known_range=va.value_range))
        for eff in effects.ALL:  # effects that refine the item from the object (clip: the edited label volume)
            eff.adjust_item(items[-1], obj, va)
        if va.labels is not None:  # overlapping structures: the list's order and visibility (docs/segmentations.md)
            from . import labels as _labels
            _labels.resolve_overlaps(items[-1], fs, va.key[0])
    return items


def background(scene):
    w = scene.world
    c = tuple(w.color) if w is not None else (0.0, 0.0, 0.0)
    return (float(c[0]), float(c[1]), float(c[2]), 1.0)


def resolution(scene):
    r = scene.render
    return (max(1, int(r.resolution_x * r.resolution_percentage / 100)),
            max(1, int(r.resolution_y * r.resolution_percentage / 100)))


def camera_view(engine, depsgraph, name="", width=None, height=None) -> View:
    scene = depsgraph.scene
    cam = scene.camera
    if cam is None:
        raise FabricaError("the scene has no active camera: add one (Add > Camera) and set it active")
    W, H = (width, height) if width else resolution(scene)
    r = scene.render
    cam_eval = cam.evaluated_get(depsgraph)
    model = engine.camera_model_matrix(cam_eval, use_spherical_stereo=False) if name else cam_eval.matrix_world
    proj = cam_eval.calc_matrix_camera(depsgraph, x=W, y=H, scale_x=r.pixel_aspect_x, scale_y=r.pixel_aspect_y)
    if name:
        sx = engine.camera_shift_x(cam_eval, use_spherical_stereo=False)
        proj = np.array(proj, dtype=np.float64)
        # calc_matrix_camera already holds the camera's own shift; multiview adds the per-eye shift.
        proj[0, 2] += 2.0 * (sx - cam_eval.data.shift_x) * (max(W, H) / W if W < H else 1.0)
    return View(name, np.linalg.inv(np.array(model, dtype=np.float64)), np.array(proj, dtype=np.float64), W, H)


def snapshot(engine, depsgraph, views=None) -> SceneDesc:
    scene = depsgraph.scene
    views = views if views is not None else [camera_view(engine, depsgraph)]
    from . import meshes
    problems = []  # volumes skipped (unreadable): the engine reports them, the frame renders without them
    desc = SceneDesc(views=views, volumes=volume_items(depsgraph, problems), settings=render_settings(scene),
                     background=background(scene), film_transparent=scene.render.film_transparent,
                     frame=scene.frame_current, effects=_effect_settings(scene.fabrica, "scene"),
                     meshes=meshes.mesh_items(depsgraph))
    desc.problems = problems
    return desc
