"""A second node that publishes as the arm, or as the camera, for the guard's tests.

    python -m tests.ros.spoofer --master-uri URI [--offset-mm 30] [--ramp-mm-s 0]
        [--to-m 28] [--camera] [--wait]

As the arm: it follows the real `/PSM1/setpoint_cp` (where the simulated arm is; not
measured_cp, where it publishes itself) and publishes it on measured_cp at 100 Hz,
stamped now, `--offset-mm` off along x and ramping away at `--ramp-mm-s` (at most `--to-m`);
when the arm falls silent it goes on from the last pose it saw. As the camera: a black
`bgr8` frame on `/endoscope/left/image_raw` at 30 Hz. With `--wait` it advertises nothing
until a line comes on stdin (the node is up, the topics not yet). It prints `node NAME`
once up, and `first T` (time.monotonic) when it publishes its first message to a
subscriber; first `uri URI`, its address.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--master-uri", required=True)
    parser.add_argument("--arm-namespace", default="PSM1")
    parser.add_argument("--offset-mm", type=float, default=30.0)
    parser.add_argument("--ramp-mm-s", type=float, default=0.0)
    parser.add_argument("--to-m", type=float, default=28.0)
    parser.add_argument("--camera", action="store_true")
    parser.add_argument("--wait", action="store_true")
    args = parser.parse_args()

    from app.ros.ral import Ral, ensure_ros

    ensure_ros()
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import Image

    ral = Ral("spoofer", args.master_uri)
    seen: list = []
    topic = f"/{args.arm_namespace}/measured_cp"
    if not args.camera:
        ral.subscriber(f"/{args.arm_namespace}/setpoint_cp", PoseStamped, seen.append,
                       queue_size=1)
    import rospy

    print(f"uri {rospy.get_node_uri()}", flush=True)
    print(f"node {ral.node_name}", flush=True)
    if args.wait:
        sys.stdin.readline()
    if args.camera:
        publisher = ral.publisher("/endoscope/left/image_raw", Image, queue_size=2)
        period_s = 1 / 30
    else:
        publisher = ral.publisher(topic, PoseStamped, queue_size=2)
        period_s = 0.01
    began, first = time.monotonic(), None
    while not ral.is_shutdown():
        if args.camera:
            message = Image(height=240, width=320, encoding="bgr8", step=960,
                            data=bytes(240 * 960))
        else:
            if not seen:
                time.sleep(0.005)
                continue
            message = PoseStamped()
            message.pose = copy.deepcopy(seen[-1].pose)
            del seen[:-1]
            away_m = min(args.to_m, args.offset_mm / 1000
                         + args.ramp_mm_s / 1000 * (time.monotonic() - began))
            message.pose.position.x += away_m
        message.header.stamp = ral.now()
        connected = publisher.get_num_connections() > 0
        publisher.publish(message)
        if connected and first is None:
            first = time.monotonic()
            print(f"first {first}", flush=True)
        time.sleep(period_s)


if __name__ == "__main__":
    main()
