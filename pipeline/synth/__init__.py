"""Synthetic stereo surgical recordings with exact ground-truth disparity (``siamdepth synth``).

What a recording is
    A deformable tissue surface (a world height field ``Z = h(X, Y, t)``, 40-200 mm in front of the
    endoscope: smooth random relief, folds, breathing / pulsing / peristaltic deformation) with a world
    albedo (mottled pink-red tissue, a branching vessel network, fat-like yellow patches), lit by one light
    at the endoscope tip (inverse-square falloff, a spot-like angular falloff, Lambertian diffuse and
    Blinn-Phong specular per view). The rig moves slowly along a smooth path. Some recordings have a grey
    metallic instrument shaft (a cylinder with a rounded tip, closed-form ray intersection) moving in front
    of the tissue; surfaces are composited by nearest depth. Sensor noise and vignetting are applied to the
    raw images.

In-vivo phenomena (version 3, strong haze diffuse since version 4; ``phenomena``, ``effects``, ``docs/synthetic.md``)
    Per recording a level (``off`` / ``moderate`` / ``strong``) and strengths drawn from ``(seed, index)``:
    drifting smoke with its own parallax, motion blur (camera tremor and pans, instrument motion), defocus
    away from a focal depth, low-texture regions (pale fat, fascia, a flat wet blood pool), an instrument
    near the lens (up to 20 % of the width in disparity), saturating view-dependent specular flare, H.264
    at a lower quality. Geometry and albedo phenomena are part of the ray-cast scene; the image-space ones
    (haze, blur, glare) are applied after it (``render.observe``), so the ground truth is the sharp,
    haze-free frame's.

Geometry (how the ground truth is exact)
    A stereo calibration ``K1 D1 K2 D2 R T`` is drawn per recording (lens distortion, a small relative
    rotation, baseline 4-6 mm, right camera at +x, so ``T[0] < 0``), and the pipeline's own rectification
    ``calib.compute_rectification(calib, (W, H), alpha=0.0)`` gives ``R1 R2 P1 P2``. Both views are ray cast
    IN THAT RECTIFIED FRAME (left camera centre at the origin, right camera at ``(+B, 0, 0)``, shared focal
    ``f`` and principal point) on a canvas with a margin around the ``W x H`` rectified image. The raw video
    frame is then made by mapping every raw (distorted, unrectified) pixel to its rectified position
    (``cv2.undistortPointsIter`` with ``R1|R2, P1|P2``) and resampling the canvas. So the written video is NOT
    rectified, and the ground truth is exactly in the frame that rectifying it with the written calibration
    produces.

Ground truth (``gt_disparity.npz``, one per recording)
    ``left``, ``right``: uint16 ``(F, H, W)`` = round(disparity_px * 64); 0 = invalid (not used: every
    pixel hits a surface); ``scale`` = 64 (``GT_SCALE``). Disparity is positive, ``d = f * B / Z`` in rectified pixels at
    the full per-view size: a left pixel ``(x, y)`` is seen in the right view at ``(x - d, y)``; a right
    pixel ``(x, y)`` in the left view at ``(x + d, y)``. ``occ_left`` / ``occ_right``: bool ``(F, H, W)``,
    True where the point is not visible in the other rectified view (hidden behind a nearer surface, or
    outside its ``W x H`` frame).

Determinism
    Everything derives from ``(seed, recording index)``; the H.264 encoder runs with one thread, the npz
    entries carry a fixed timestamp, ``scene.json`` holds no time: the same seed gives byte-identical
    files (on the same machine and library versions).

Modules
    ``params`` (the set, its recordings, their random parameters), ``phenomena`` (their in-vivo phenomena),
    ``scene`` (what a recording's frames share), ``instrument`` (the shafts), ``render`` (one frame: ray
    casting, shading, phenomena, ground truth), ``effects`` (the image-space phenomena as pure functions),
    ``write`` (files, and the set as stage entries exported into the set folder).
"""
from pipeline.synth.params import (
    DEFAULT,
    DEFAULT_OUT,
    DEPTH_RANGE_MM,
    FPS,
    GT_SCALE,
    LEVELS,
    SPLITS,
    TISSUE_DEPTH_MM,
    VERSION,
    RecordingSpec,
    SceneParams,
    SynthConfig,
    default_manifest_text,
    frames_of,
    manifest_text,
    recording_specs,
)
from pipeline.synth.render import draw_scene_params, render_ideal_pair, render_observed_pair
from pipeline.synth.scene import Scene, build_scene, rig_pose
from pipeline.synth.write import (
    DONE_NAME,
    MANIFEST_NAME,
    STAGE,
    default_jobs,
    generate,
    is_complete,
    recording_stage,
    render_recording,
    write_recording,
)

__all__ = ["DEFAULT", "DEFAULT_OUT", "DEPTH_RANGE_MM", "DONE_NAME", "FPS", "GT_SCALE", "LEVELS", "MANIFEST_NAME",
           "SPLITS", "STAGE", "TISSUE_DEPTH_MM", "VERSION", "RecordingSpec", "Scene", "SceneParams", "SynthConfig",
           "build_scene", "default_jobs", "default_manifest_text", "draw_scene_params", "frames_of", "generate", "is_complete",
           "manifest_text", "recording_specs", "recording_stage", "render_ideal_pair", "render_observed_pair",
           "render_recording", "rig_pose", "write_recording"]
