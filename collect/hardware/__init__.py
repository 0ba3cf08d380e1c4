"""The hardware: what a real rig is made of and how it is reached without the simulator — depth cameras behind one
`CameraSource` interface (`camera_source`: frames, and the one way a frame becomes a processed cloud; `realsense`
live and recorded; `mcap_camera`, ROS 2 recordings; `cameras.open_camera`, the ``--camera`` registry), the
ChArUco hand–eye `calibration` that places a camera in the robot's base frame, and the robot interface
(`robot_io`: `RobotInterface`, the `SafeRobot` safety layer, and the Franka, xArm and UR adapters).

It may import `dp3_toolkit.dataset`, `collect.errors` and `collect.rotations`, and each device's SDK only when that
device is chosen; it never imports the simulated workcell (`collect.sim`, which implements these interfaces) or the
recording front-ends at `collect/`'s root. A new camera or robot adapter lands here; its name goes into the
registry (`cameras.py`, `collect/connect.py`), which nothing it lists imports.
"""
