"""A thin ROS 2 node over the exported GMR detector (``ivadjax.deploy``, numpy only).

Subscribes to the end-effector pose relative to the object (``geometry_msgs/PoseStamped``)
and to the wrist wrench (``geometry_msgs/WrenchStamped``); on every wrench message it
scores the latest pair and publishes the decision (``std_msgs/Bool`` on ``~/anomaly``)
and the probability of an anomaly (``std_msgs/Float64`` on ``~/probability``).

Its parameters are those of the export's parameter file, so

    ros2 run <your_pkg> ros2_node --ros-args --params-file detector.yaml \
        -p model_path:=detector.yaml

starts it, and the operator parameters (``thresholds``, ``alpha``, ``false_alarm_rate``)
can be changed while it runs (``ros2 param set /ivadjax_gmr_detector alpha 3.0``).

rclpy is imported only in ``build_node`` and ``main``; the message handlers below are
plain functions of message-shaped objects (anything with the attributes of the
geometry_msgs messages), so they run and are tested without ROS.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Optional

import numpy as np

import ivadjax.deploy

OPERATOR_PARAMETERS = ("thresholds", "alpha", "false_alarm_rate")


def pose_features(msg) -> dict:
    """``geometry_msgs/Pose(Stamped)`` -> ``ee_x, ee_y, ee_z`` (m), ``ee_roll, ee_pitch,
    ee_yaw`` (rad, ZYX Euler angles of the orientation quaternion)."""
    pose = getattr(msg, "pose", msg)
    p, q = pose.position, pose.orientation
    roll = math.atan2(2 * (q.w * q.x + q.y * q.z), 1 - 2 * (q.x * q.x + q.y * q.y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (q.w * q.y - q.z * q.x))))
    yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
    return {"ee_x": p.x, "ee_y": p.y, "ee_z": p.z, "ee_roll": roll, "ee_pitch": pitch,
            "ee_yaw": yaw}


def wrench_features(msg) -> dict:
    """``geometry_msgs/Wrench(Stamped)`` -> ``force_x..z`` (N), ``torque_x..z`` (N m)."""
    w = getattr(msg, "wrench", msg)
    f, t = w.force, w.torque
    return {"force_x": f.x, "force_y": f.y, "force_z": f.z,
            "torque_x": t.x, "torque_y": t.y, "torque_z": t.z}


def check_features(runtime) -> None:
    """Raises ``ValueError`` if the export needs features these topics do not give."""
    known = {
        "ee_x", "ee_y", "ee_z", "ee_roll", "ee_pitch", "ee_yaw",
        "force_x", "force_y", "force_z", "torque_x", "torque_y", "torque_z"}
    missing = [n for n in runtime.input_names + runtime.output_names if n not in known]
    if missing:
        raise ValueError(f"the export needs features {missing} that the pose and wrench topics "
                         f"do not provide; known: {sorted(known)}")


def feature_vectors(latest: Mapping[str, float], runtime):
    """``(x_in[1, I], x_out[1, O])`` in the export's column order, or None if incomplete."""
    try:
        x_in = [latest[n] for n in runtime.input_names]
        x_out = [latest[n] for n in runtime.output_names]
    except KeyError:
        return None
    return np.asarray([x_in], np.float64), np.asarray([x_out], np.float64)


def decide(runtime, latest: Mapping[str, float]) -> Optional[dict]:
    """Scores the latest features: ``{"anomaly", "probability", "confidence", "eps"}``.

    ``probability`` is that of an anomaly: ``conf`` if anomalous, ``1 - conf`` otherwise.
    None while a topic has not sent a message yet.
    """
    xs = feature_vectors(latest, runtime)
    if xs is None:
        return None
    out = runtime.score(*xs)
    pred, conf = bool(out.pred[0]), float(out.conf[0])
    return {"anomaly": pred, "probability": conf if pred else 1.0 - conf,
            "confidence": conf, "eps": float(out.eps[0])}


class Handlers:
    """The node's state and callbacks without ROS: latest features and the runtime."""

    def __init__(self, runtime):
        check_features(runtime)
        self.runtime = runtime
        self.latest: dict = {}

    def on_pose(self, msg) -> None:
        self.latest.update(pose_features(msg))

    def on_wrench(self, msg) -> Optional[dict]:
        """Stores the wrench and returns the decision (to publish), or None."""
        self.latest.update(wrench_features(msg))
        return decide(self.runtime, self.latest)

    def on_parameters(self, params: Mapping[str, Any]) -> None:
        """Applies operator parameter changes ``{name: value}`` (others are ignored).

        Raises ``ValueError`` (the runtime is left unchanged) for a bad value.
        """
        changes = {k: v for k, v in params.items() if k in OPERATOR_PARAMETERS}
        if "thresholds" in changes:
            shape = params.get("thresholds_shape", np.shape(self.runtime.thresholds))
            changes["thresholds"] = np.asarray(changes["thresholds"], np.float64).reshape(shape)
        if changes:
            self.runtime = self.runtime.with_parameters(**changes)


def build_node(model_path: str, node_name: str = "ivadjax_gmr_detector"):  # pragma: no cover
    """The rclpy node (imports rclpy and the message packages here only)."""
    import rclpy.node
    from geometry_msgs.msg import PoseStamped, WrenchStamped
    from rcl_interfaces.msg import SetParametersResult
    from std_msgs.msg import Bool, Float64

    runtime = ivadjax.deploy.load(model_path)
    handlers = Handlers(runtime)

    class DetectorNode(rclpy.node.Node):
        def __init__(self):
            super().__init__(node_name, allow_undeclared_parameters=True,
                             automatically_declare_parameters_from_overrides=True)
            current = {"thresholds": np.asarray(runtime.thresholds).ravel().tolist(),
                       "alpha": runtime.alpha}
            if runtime.false_alarm_rate is not None:
                current["false_alarm_rate"] = float(runtime.false_alarm_rate)
            for name, value in current.items():
                if not self.has_parameter(name):
                    self.declare_parameter(name, value)
            handlers.on_parameters({p: self.get_parameter(p).value for p in current})
            self.add_on_set_parameters_callback(self._on_set)
            self.pub_anomaly = self.create_publisher(Bool, "~/anomaly", 10)
            self.pub_prob = self.create_publisher(Float64, "~/probability", 10)
            self.create_subscription(PoseStamped, "pose", handlers.on_pose, 10)
            self.create_subscription(WrenchStamped, "wrench", self._on_wrench, 10)

        def _on_set(self, params):
            try:
                handlers.on_parameters({p.name: p.value for p in params})
            except ValueError as err:
                return SetParametersResult(successful=False, reason=str(err))
            return SetParametersResult(successful=True)

        def _on_wrench(self, msg):
            out = handlers.on_wrench(msg)
            if out is not None:
                self.pub_anomaly.publish(Bool(data=out["anomaly"]))
                self.pub_prob.publish(Float64(data=out["probability"]))

    return DetectorNode()


def main(argv=None):  # pragma: no cover
    import sys

    import rclpy

    rclpy.init(args=argv)
    from rclpy.utilities import remove_ros_args

    args = remove_ros_args(sys.argv if argv is None else argv)
    probe = rclpy.create_node("ivadjax_gmr_detector_args", allow_undeclared_parameters=True,
                              automatically_declare_parameters_from_overrides=True)
    path = probe.get_parameter("model_path").value if probe.has_parameter("model_path") \
        else (args[1] if len(args) > 1 else None)
    probe.destroy_node()
    if not path:
        raise SystemExit("pass -p model_path:=detector.yaml (or the path as an argument)")
    node = build_node(path)
    try:
        rclpy.spin(node)
    finally:
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":  # pragma: no cover
    main()
