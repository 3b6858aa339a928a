"""ClearField on ROS 1: everything that imports rospy lives in this package, behind
`app.ros.ral` (publisher, subscriber, now, rate), so that a ROS 2 layer can stand beside it
where rclpy exists. `core` never imports it.

- `ral`: the thin layer, and finding Debian's ROS 1 from the project's venv;
- `msgs`: crtk_msgs, generated with genpy from the two .msg files in `msg/`;
- `crtk`: ClearField's own CRTK client of one arm (`CrtkArm`, the loop's arm port);
- `devices`: the stereo endoscope on image topics, the suction valve on a Bool topic;
- `guard`: who may publish as the arm and the camera (pure Python, for ROS 2 too);
- `sim_node`: `clearfield sim ros`, the simulated cavity served as the hardware would be;
- `check`: `clearfield robot check`, the self-test before a session.
"""
