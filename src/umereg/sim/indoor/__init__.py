"""Indoor RGB-D simulator: procedural rooms and apartments, a Kinect-like depth camera,
hand-held scanning walks, and 3DMatch-style fused fragments with exact ground truth.

Typical use::

    from umereg.sim import indoor

    out = indoor.write_indoor_scene("out/sim-scene-3", scene_seed=3, n_fragments=20)
    # -> cloud_bin_K.ply, gt.log (T maps cloud_bin_j into cloud_bin_i), gt_overlap.log, scene.json

    sf = indoor.make_scene_fragments(3, n_fragments=10)          # in memory
    pairs = indoor.fragment_pairs(sf, min_overlap=0.3)           # 3DMatch-style (> 30 %)
    lo = indoor.fragment_pairs(sf, min_overlap=0.1, max_overlap=0.3)  # 3DLoMatch-style

    scene = indoor.generate_scene(3)                              # rooms, furniture, clutter
    poses = indoor.generate_walk(scene, 500, seed=0)              # (500, 4, 4) T_world_camera
    depth = indoor.render_depth(scene, poses[0], "kinect", np.random.default_rng(0))
    pts = indoor.depth_to_points(depth, "kinect")                 # camera frame (x right, y down, z fwd)

See ``docs/simulator_indoor.md``.
"""

from umereg.sim.indoor.camera import CAMERAS, DepthCamera, cast_frame, depth_to_points, get_camera, render_depth
from umereg.sim.indoor.fragments import Fragment, fuse_points, make_fragment, make_fragments
from umereg.sim.indoor.pairs import (
    OVERLAP_RADIUS,
    FragmentPair,
    SceneFragments,
    fragment_overlap,
    fragment_pairs,
    make_scene_fragments,
    overlap_ratio,
)
from umereg.sim.indoor.room import (
    GENERATOR_VERSION,
    KIND_NAMES,
    ROOM_TYPES,
    IndoorScene,
    cached_scene,
    empty_room,
    generate_scene,
)
from umereg.sim.indoor.trajectory import free_space, generate_walk
from umereg.sim.indoor.writer import write_gt_log, write_gt_overlap, write_indoor_scene

__all__ = [
    "CAMERAS",
    "DepthCamera",
    "Fragment",
    "FragmentPair",
    "GENERATOR_VERSION",
    "IndoorScene",
    "KIND_NAMES",
    "OVERLAP_RADIUS",
    "ROOM_TYPES",
    "SceneFragments",
    "cached_scene",
    "cast_frame",
    "depth_to_points",
    "empty_room",
    "fragment_overlap",
    "fragment_pairs",
    "free_space",
    "fuse_points",
    "generate_scene",
    "generate_walk",
    "get_camera",
    "make_fragment",
    "make_fragments",
    "make_scene_fragments",
    "overlap_ratio",
    "render_depth",
    "write_gt_log",
    "write_gt_overlap",
    "write_indoor_scene",
]
