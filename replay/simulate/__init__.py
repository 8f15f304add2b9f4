"""Synthetic recorded sessions with ground truth: a robot holds an elastic tool, a contact load deforms it.

:func:`simulate_session` writes one log (ROS 2 MCAP file, ROS 1 ``.bag`` or ROS 2 bag folder) and a
ground-truth sidecar ``.npz`` beside it, and returns a :class:`SessionInfo`.

The scene (world frame: z up, metres; the table top is the plane z = 0):

* A static robot holds a built-in tool (:mod:`virdo_est.dataset.tools`) by its handle in a two-finger gripper;
  or a user's tool (``SessionConfig.mesh_file`` + ``spec_file``, or ``dataset`` + ``object``) held where its
  spec's ``[fixture]`` box says (the fingers close on the surface inside that box and occlude it), loaded at its
  spec's load patches with their forces (``LoadConfig.spec_loads``).
  TF chain ``world → base → flange → ft_sensor → tool``; the ``tool`` frame is the tool's object (mesh)
  frame of docs/interfaces.md (handle along +x from x = 0). ``base → flange`` is on ``/tf`` (50 Hz by
  default), everything else on ``/tf_static`` (one message at the start; latched in ROS 1).
* A contact load pushes on the tool from below (tool −z side, force mostly along tool +z): it is zero for
  the first *static* stretch (unloaded frames for tare / object-pose calibration), ramps up, moves along
  the blade towards the tip, releases, and stays zero to the end. The tool deforms by linear P2 finite
  elements (:class:`virdo_est.dataset.fem.ElasticModel`, factorised once): the path is sampled by a few
  load *stations* (surface patches), each solved once for unit forces; at any time the load is split
  linearly between the two neighbouring stations, which is itself an exact linear FEM load case, so every
  frame's shape is exact for the load it reports (no approximation beyond linear elasticity). The
  pushing object itself is not rendered (only the tool, the gripper and the table are in the depth
  images). The tool's own weight is not applied to the FEM (the nominal shape is unsagged), but it is in
  the F/T reading.
* A depth camera is static in the world (``camera_link`` and ``camera_depth_optical_frame``, REP-103,
  optical z forward). Depth 640 × 480 at 30 Hz, rendered with open3d raycasting (:mod:`virdo_est.render`)
  with the table and the gripper (whose upper finger occludes part of the handle) in the scene, then
  depth-dependent noise and dropout at grazing angles, edges and speckle. Encoded ``16UC1`` millimetres
  (0 = invalid) or ``32FC1`` metres (NaN = invalid), as a raw ``sensor_msgs/Image`` or, with
  ``camera.transport = "compressedDepth"``, as image_transport's ``…/compressedDepth`` ``sensor_msgs/CompressedImage``
  (PNG; 32FC1 as quantised inverse depth). A ``sensor_msgs/CameraInfo`` (plumb_bob, D = 0) comes with every image.
* F/T at 500 Hz as ``geometry_msgs/WrenchStamped`` in ``ft_sensor``: the wrench the tool exerts on the
  sensor (docs/interfaces.md), i.e. ``bias + weight + contact + noise`` with the torque about the sensor
  origin; weight = mass × g at the centre of mass (mass = density × volume of the tet mesh; the gripper is
  massless). After removing bias and weight, the force part is ``f_contact`` and ``u = -R_tool_sensor @
  f_contact`` is the fixture reaction of the FEM.
* Optionally (``RigConfig.ft_calibration_poses``), before the first depth frame the unloaded wrist turns
  the sensor about its origin through up to 8 orientations, each held still (1 s by default), then comes
  home: F/T and TF are recorded through it (no depth), so ``virdo-est calibrate ft`` can separate the
  bias from the payload.

Log times are the header stamps plus a small fixed latency per sensor (depth 8 ms, F/T 1 ms, TF 0.5 ms),
so ``log_time_ns != header_stamp_ns`` on purpose. Options for robustness tests: depth encoding, topic-name
overrides, extra unrelated topics (``/joint_states``, a small colour image, a status string), dropping a
fraction of the depth frames, and uniform timestamp jitter (stamps and log times, per message, kept
monotonic per topic). Everything is deterministic by ``seed`` (independent random streams for depth noise,
F/T noise, jitter and drops).

Ground-truth sidecar: ``truth_path_for(log)`` (``run.mcap`` / ``run.bag`` / folder ``run`` → ``run.truth.npz``),
its keys in :mod:`replay.simulate.truth`.

The package by role: :mod:`~replay.simulate.config` (the configuration dataclasses, :class:`SessionInfo`),
:mod:`~replay.simulate.load` (the tool and its FEM load stations), :mod:`~replay.simulate.scene` (rig, wrist
motion, gripper and table meshes), :mod:`~replay.simulate.messages` (the ROS messages),
:mod:`~replay.simulate.truth` (the sidecar) and :mod:`~replay.simulate.session` (:func:`simulate_session`, in
steps); the log goes through :mod:`replay.sinks.logwriter`. The package's names are imported lazily (the stub
``__init__.pyi`` lists them), so that the truth helpers, which a replay of any log calls, do not load the
simulator's meshing and rendering stack (0.27 s of imports measured here, open3d's visualisation and trimesh
among them).
"""

from __future__ import annotations

import lazy_loader

# The public names are those of __init__.pyi (editors and type checkers read it), each imported on first use.
__getattr__, __dir__, __all__ = lazy_loader.attach_stub(__name__, __file__)
