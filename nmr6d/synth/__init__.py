"""Synthetic Kaggle-format scenes: ``nmr6d synth --out DIR --images N --seed S --scale 0.25``.

Output folder (laid out like the Kaggle PKU/Baidu set; see docs/formats.md)
---------------------------------------------------------------------------
::

    train.csv                     ImageId,PredictionString; 7 numbers per car model_id a b c x y z
    train_images/<id>.jpg         RGB, JPEG quality 90
    train_masks/<id>.jpg          ignore masks (white = ignored), only for images that have one
    car_models_json/<name>.json   the corpus (corpus.write_corpus), all models
    camera/camera_intrinsic.txt   fx fy cx cy (+ width, height) of the written frame, see below
    train_instances/<id>.png      EXTRA: uint16, 0 = background, k = k-th car of the csv row
    train_meta/<id>.json          EXTRA: per-car visible pixels / fraction, see below
    synth_config.json             EXTRA: the settings the folder was generated with
    test_images/<id>.jpg          with ``--test-images N``: a test part, no labels
    test_masks/<id>.jpg           its ignore masks

Frames: the 3384 x 2710 Kaggle frame scaled by ``scale`` (default 0.25: 846 x 678), intrinsics
``Intrinsics.kaggle(scale)`` (corner-origin pixels). ``camera_intrinsic.txt`` holds Kaggle's
four lines ``fx = ...;``, ``fy``, ``Cx``, ``Cy`` (already scaled, pixels of the written images)
and two more, ``width = W;`` and ``height = H;`` (read by :func:`nmr6d.data.read_camera_file`).

Poses (labels): ``a b c`` radians, R = Rz(c) @ Ry(b) @ Rx(a), applied to the model's pose-frame
vertices (:meth:`CarModel.pose_vertices`); ``x y z`` metres, OpenCV camera frame (x right, y down,
z forward). Of the two Euler triples of a rotation the one with |a| <= pi/2 is written, every
angle wrapped to (-pi, pi]. Floats are written in round-trip form: re-rendering the csv poses
reproduces the instance masks exactly.

Scenes
------
Per image, a road plane tilted with the camera: y = h0 + s z (h0 ~ 1.5 m, s ~ 0.17, i.e. the
plane is rotated by atan(s) about the camera x axis; pixels below the horizon row
v = cy + fy s see the road). On it: 2-5 lanes (the camera in one of them, sometimes oncoming
lanes on the left), optional rows of parked cars beside the road (parallel, or angled /
perpendicular), sometimes a cross street with crossing cars, and a few cars at any heading.
1-15 visible cars (a triangular distribution peaking at 12) are placed by rejection sampling
(z in 5-120 m, denser near the camera; no two footprints, rectangles 0.3 m larger than the cars,
overlap, so no two cars intersect in 3-D); cars wholly hidden behind nearer ones are removed and
the scene topped up (up to 4 rounds).
Each car sits on the road with its wheels on the plane: R = Rx(-atan s) @ Rz(pi) @ Ry(psi) @ dR
with psi the heading on the road and dR a small random (suspension / camber) rotation of about
1 degree. Hence for cars driving along the road a ~ atan(s) ~ 0.17 rad, b ~ psi, c ~ +-pi; for
oncoming cars a ~ -0.17 and for crossing cars a ~ 0 (the tilt becomes a roll).

All cars render into one view through the hard z-buffer (they occlude each other). Cars with no
visible pixel (out of frame or hidden) are dropped. About half the images get ignore regions
(convex polygons over a cluster of far cars, z > 40 m, or a far patch at the horizon), as
Kaggle's masks do: every car with half or more of its visible pixels inside, and every car
occluded by such a car, is left out of train.csv (its pixels are covered by the mask and are 0 in
the instance PNG); the mask never covers a labelled car's visible pixels. So a labelled car's
instance mask equals its mask re-rendered with the labelled cars alone.

RGB: sky gradient with cloud noise, a skyline of building blocks with windows, asphalt with
multi-scale noise, lane markings, sidewalks; soft shadows under cars; cars shaded per face with
ambient + two-sided Lambert from the face normal, one colour per car, dark glass (faces wholly
above 0.6 of the height, not roof) and dark rubber / underbody (face centroid in the lowest
0.2 m); haze with distance; slight blur and noise.

train_meta/<id>.json: ``image_id``, ``index``, ``seed``, ``scale``, ``width``, ``height``,
``intrinsics`` {fx, fy, cx, cy}, ``road`` {h0 (m), slope}, ``has_mask``, ``cars`` (csv order):
``model_id``, ``pose`` [a, b, c, x, y, z], ``visible_pixels`` (pixels of the car in the image),
``alone_pixels`` (pixels when rendered alone, inside the image frame, so truncation by the border
does not count as occlusion), ``visible_fraction`` = visible / alone, ``area`` = visible /
scale^2 (an estimate of the full-resolution visible area, px), ``bbox`` [u0, v0, u1, v1] of the
visible pixels (px, corner-origin, u1 / v1 exclusive), ``group`` (where it was placed: "lane",
"parked", "cross" or "any"); ``ignored_cars`` (same fields; not in the csv).

Determinism and resuming: image ``index`` uses ``numpy.random.default_rng([seed, index, salt])``
only, so images do not depend on each other or on the number of images. Every file is written
atomically (temp file + ``os.replace``); the meta file is written last and marks the image done.
A rerun into the same folder skips finished images, redoes unfinished ones, then rebuilds
train.csv (atomically) from the meta records of images 0..N-1. A folder generated with other
settings (seed, scale, models, corpus) is refused.

Modules, one job each, in the order they build on each other: :mod:`.common` (format, angles,
per-model data), :mod:`.render` (silhouettes through the hard z-buffer), :mod:`.layout`
(scene sampling), :mod:`.appearance` (background and shading), :mod:`.image` (one image),
:mod:`.dataset` (the folder on disk), :mod:`.cli` (the ``nmr6d synth`` command). The names
below load their module on first use (``nmr6d synth --help`` imports no renderer).
"""

from __future__ import annotations

from nmr6d.lazy import lazy_exports

# name -> the submodule that defines it (relative to this package)
_WHERE = {
    "canonical_euler": ".common", "JPEG_QUALITY": ".dataset", "TEST_OFFSET": ".dataset",
    "generate_dataset": ".dataset", "main": ".cli", "register": ".cli", "SynthImage": ".image",
    "generate_image": ".image", "image_id_for": ".image", "SceneRender": ".render",
    "render_alone": ".render", "render_instances": ".render", "render_scene": ".render",
}
_SUBMODULES = ("appearance", "cli", "common", "dataset", "image", "layout", "render")


__getattr__, __dir__ = lazy_exports(__name__, _WHERE, _SUBMODULES)

__all__ = sorted(_WHERE)
