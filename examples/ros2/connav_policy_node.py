r"""ROS 2 node: drive one robot of a connav team with an exported policy at 10 Hz.

Subscribes to the robot's 360-degree ``sensor_msgs/LaserScan``, to the motion-capture
poses (``geometry_msgs/PoseStamped``, world frame) of every robot of the team and of the
goal, and publishes ``geometry_msgs/Twist`` on ``cmd_vel`` (base frame: x forward, y left;
``angular.z`` stays 0, the policy does not steer the heading) from a 10 Hz timer, as in the
paper's experiments (section IV-B). The policy runs in `connav_env.deploy.PolicyRuntime`
(numpy + onnxruntime, no torch). See ``README.md`` beside this file.

Run (ROS 2 Humble or newer, after ``pip install "connav_env[deploy]"``)::

    python3 connav_policy_node.py --ros-args -p policy:=/path/to/policy.onnx -p n_robots:=4 \
        -p robot_index:=0 -r scan:=/robot_0/scan -r cmd_vel:=/robot_0/cmd_vel

Safety: until every input has arrived, whenever one is older than ``max_age`` seconds, and
whenever the runtime rejects an input, the node publishes a zero Twist (and says why, at
most once a second); it also sends a zero Twist when it is stopped with Ctrl-C.
"""

from __future__ import annotations

import math

import numpy as np
import rclpy
from geometry_msgs.msg import PoseStamped, Twist
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import LaserScan

from connav_env.deploy import PolicyRuntime, body_to_world


def yaw_of(q) -> float:
    """Heading (rotation about z, rad) of a ``geometry_msgs/Quaternion``."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


class ConnavPolicyNode(Node):
    """Scan and poses in, ``cmd_vel`` out, one policy step per timer tick.

    Parameters (ROS): ``policy`` (path of the ``.onnx``), ``n_robots``, ``robot_index`` (this
    robot's index in the team, 0-based), ``pose_topics`` (the pose topic of every robot, in
    team order, own one included; default ``/robot_<i>/pose``), ``goal_topic`` (default
    ``/goal/pose``), ``rate_hz`` (10.0), ``laser_yaw`` (yaw of the laser frame in the base
    frame, rad), ``resample`` (``nearest`` or ``min``), ``max_age`` (seconds, 0.5).
    """

    def __init__(self) -> None:
        super().__init__("connav_policy")
        policy = self.declare_parameter("policy", "").value
        n_robots = int(self.declare_parameter("n_robots", 4).value)
        self.index = int(self.declare_parameter("robot_index", 0).value)
        default_topics = [f"/robot_{i}/pose" for i in range(n_robots)]
        pose_topics = list(self.declare_parameter("pose_topics", default_topics).value)
        goal_topic = self.declare_parameter("goal_topic", "/goal/pose").value
        rate_hz = float(self.declare_parameter("rate_hz", 10.0).value)
        laser_yaw = float(self.declare_parameter("laser_yaw", 0.0).value)
        resample = self.declare_parameter("resample", "nearest").value
        self.max_age = float(self.declare_parameter("max_age", 0.5).value)
        if len(pose_topics) != n_robots or not 0 <= self.index < n_robots:
            raise ValueError(f"pose_topics must name {n_robots} topics and robot_index lie in "
                             f"[0, {n_robots}), got {pose_topics} and {self.index}")
        # Raises on a file exported for another team size, layout or format.
        self.runtime = PolicyRuntime(policy, n_robots=n_robots, laser_yaw=laser_yaw,
                                     resample=resample, command_frame="body")

        self.scan: LaserScan | None = None
        self.poses: list[np.ndarray | None] = [None] * n_robots  # (x, y, yaw), world frame
        self.goal: np.ndarray | None = None
        self.stamps: dict[str, float] = {}  # receive times (node clock), for staleness
        self.last_world_cmd = np.zeros(2)  # the simulator observes the last applied command

        self.create_subscription(LaserScan, "scan", self.on_scan, qos_profile_sensor_data)
        for i, topic in enumerate(pose_topics):
            self.create_subscription(PoseStamped, topic, lambda msg, i=i: self.on_pose(i, msg),
                                     qos_profile_sensor_data)
        self.create_subscription(PoseStamped, goal_topic, self.on_goal, 10)
        self.cmd_pub = self.create_publisher(Twist, "cmd_vel", 10)
        self.timer = self.create_timer(1.0 / rate_hz, self.on_timer)
        self._last_warning = -math.inf
        self.get_logger().info(f"connav policy {policy}: robot {self.index} of {n_robots}, "
                               f"{rate_hz:g} Hz, v_max {self.runtime.spec.max_speed} m/s")

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def on_scan(self, msg: LaserScan) -> None:
        """Keep the newest scan."""
        self.scan = msg
        self.stamps["scan"] = self._now()

    def on_pose(self, i: int, msg: PoseStamped) -> None:
        """Keep robot i's newest world pose as (x, y, yaw)."""
        p = msg.pose.position
        self.poses[i] = np.array([p.x, p.y, yaw_of(msg.pose.orientation)])
        self.stamps[f"pose {i}"] = self._now()

    def on_goal(self, msg: PoseStamped) -> None:
        """Keep the goal's world position."""
        self.goal = np.array([msg.pose.position.x, msg.pose.position.y])
        self.stamps["goal"] = self._now()

    def _stale(self) -> list[str]:
        """The inputs that are missing or older than ``max_age`` (the goal may be old)."""
        now = self._now()
        needed = ["scan", "goal"] + [f"pose {i}" for i in range(len(self.poses))]
        return [k for k in needed if k not in self.stamps or (k != "goal" and now - self.stamps[k] > self.max_age)]

    def on_timer(self) -> None:
        """One control step: publish the policy's command, or zero when an input is bad."""
        stale = self._stale()
        if stale:
            self.stop(f"waiting for fresh {', '.join(stale)}")
            return
        pose = self.poses[self.index]
        mates = [p[:2] for j, p in enumerate(self.poses) if j != self.index]
        try:
            cmd = self.runtime.act(self.scan, pose, self.last_world_cmd, self.goal, mates)
        except ValueError as err:
            self.stop(f"input rejected: {err}")
            return
        twist = Twist()
        twist.linear.x, twist.linear.y = float(cmd[0]), float(cmd[1])
        self.cmd_pub.publish(twist)
        self.last_world_cmd = body_to_world(cmd, float(pose[2]))

    def stop(self, reason: str | None = None) -> None:
        """Publish a zero Twist (and log why, at most once a second)."""
        self.cmd_pub.publish(Twist())
        self.last_world_cmd = np.zeros(2)
        if reason is not None and self._now() - self._last_warning > 1.0:
            self._last_warning = self._now()
            self.get_logger().warn(f"stopped: {reason}")


def main(args: list[str] | None = None) -> None:
    """Spin the node until Ctrl-C, then stop the robot.

    rclpy's own SIGINT handler (Humble and newer) shuts the context down before
    ``KeyboardInterrupt`` reaches this function, and a context that is shut down can no
    longer publish; so it is turned off, and the zero Twist goes out before the shutdown.
    """
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = ConnavPolicyNode()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if rclpy.ok():  # after an external shutdown nothing can be published any more
            node.stop()
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
