# The real cell for `rfusion run --robot configs/robot/ur5e.yaml` (read by
# rfusion_jax.runtime.backends.robot.robot_from_yaml). Frames and units as in
# rfusion_jax/geometry.py: world = the UR5e base frame moved to world.ur5e.base_position
# (the origin, on the table), metres, radians: the workspace (world.workspace_center_xy_m,
# 0.55 m along +x by default) is in the pendant's Base frame, so put the pile there. Every
# straight move is checked along its path (UR5e IK, table, box) before it is sent, and Ctrl-C
# stops the arm (stopL) first; keep the emergency stop at hand.

arm:                       # UR5e over RTDE (ur_rtde: pip install -e '.[robot]')
  host: 192.168.1.10       # the UR controller's IP address (e-Series: Remote Control mode)
  speed_m_s: 0.1           # moveL tool speed (m/s); 0.1 is a safe first run, at most 1.0
  accel_m_s2: 0.3          # moveL tool acceleration (m/s^2), at most 3.0
  base_m: null             # base position in the world frame [x, y, z] (m); null: the origin on the table
  tcp_from_tool: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # the tool frame (camera/antenna offsets, = flange)
                           # as a pose in the pendant's active TCP [x, y, z, rx, ry, rz]; zero if the
                           # pendant's TCP offset is zero; a TCP 0.15 m out: [0, 0, -0.15, 0, 0, 0]
  on_unreachable: clip     # a move out of the arm's reach: clip (stop on its straight line at the
                           # reach limit, as the twin does; the loop reads the pose reached) or raise
  stop_decel_m_s2: 3.0     # stopL deceleration of a safe stop (Ctrl-C, an error, a timeout), at most 10
  control_period_s: 0.008  # how often a running move is watched (s)
  timeout_margin_s: 2.0    # a move's timeout: 1.5 x its nominal duration + this (s)
  box_m: null              # [[x, y, z], [x, y, z]] the tool stays in (world, m); null: the workspace
                           # + 5 cm, fingertips on the table up to the top tool height, and the drop pose

camera:                    # RealSense (pyrealsense2), mounted at tool.camera_offset_m, axes as the tool's
  serial: null             # which camera (its serial number as a string); null: the first one found
  width: 848               # depth stream width (px); 848x480 keeps the D415's full 65 x 40 deg field of view
  height: 480              # depth stream height (px); frames are resampled to camera.width x camera.height
  fps: 30                  # depth stream rate (frames/s)
  timeout_ms: 2000         # longest wait for one frame (ms)

gripper:                   # Robotiq 2F through the Robotiq URCap's socket server on the controller
  host: null               # the URCap's host; null: arm.host
  port: 63352              # the URCap's ASCII command port
  speed: 255               # finger speed, 0..255 (the gripper's units)
  force: 100               # grip force, 0..255
  timeout_s: 5.0           # longest wait for one reply or one finger stroke (s)
  drop_m: [0.05, -0.45, 0.35]  # where set-aside items are dropped (tool position, world, m): outside
                           # the workspace (x 0.2..0.9, y -0.5..0.5 by default) and reachable; put a bin there
  drop_yaw_rad: 0.0        # tool yaw at the drop pose (rad)
  floor_clearance_m: 0.005 # a grasp never takes the fingertips closer than this to the table (m)

ranger:                    # the RFID round-trip ranger
  kind: bladerf            # bladerf: rfusion_jax.runtime.backends.bladerf.BladeRFRanger; every other
                           # key here is passed to it as a keyword (see that module for its options)
  epc: null                # the target tag's EPC (hex string): the reader's Select masks on it so only
                           # the target replies; null: every tag in range answers (they collide)
  # kind: twin-rf          # or no radio, a dry run: the twin's RF model for a virtual tag
  # tag_m: [0.55, 0.0, 0.05]    # twin-rf: where the virtual tag is (world, m)
  # tag_axis: [1.0, 0.0, 0.0]   # twin-rf: its dipole direction
  # seed: 0                     # twin-rf: noise draws
