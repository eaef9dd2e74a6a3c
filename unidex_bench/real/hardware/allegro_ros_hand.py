"""The Allegro hand through ROS 1 and the allegro_hand_ros controller nodes."""

from __future__ import annotations

import threading
import time

import numpy as np

from unidex_bench.real.drivers import DeviceError, HandDriver, JointState
from unidex_bench.real.hardware.common import ALLEGRO_JOINT_NAMES, checked_speed, checked_vector, import_library


def joint_message_to_order(names, position, velocity, joint_names: list[str]):
    """Positions and velocities of a sensor_msgs/JointState in the order of ``joint_names``.

    By name when the message names its joints, by index otherwise. Returns ``(q, dq)`` or a string
    saying why the message cannot be used.
    """
    position = np.asarray(position, dtype=np.float64)
    velocity = np.asarray(velocity, dtype=np.float64)
    n = len(joint_names)
    if len(names):
        if len(names) != len(position):
            return f"the message has {len(names)} names but {len(position)} positions"
        index = {str(name): i for i, name in enumerate(names)}
        missing = [j for j in joint_names if j not in index]
        if missing:
            return f"the message lacks the joints {missing}"
        order = [index[j] for j in joint_names]
    elif len(position) == n:
        order = list(range(n))
    else:
        return f"the message has {len(position)} unnamed positions, expected {n}"
    q = position[order]
    dq = velocity[order] if len(velocity) == len(position) else np.zeros(n)
    return q, dq


class AllegroRosHand(HandDriver):
    """Allegro hand (v4, 16 joints) through ROS 1 (``rospy``) and the allegro_hand_ros controller nodes.

    Install: on the machine with the hand's PCAN-USB adapter, ROS Noetic (``ros-noetic-ros-base``),
    the PEAK PCAN driver, and allegro_hand_ros v4 (``allegro_hand_controllers``) built in a catkin
    workspace. This process needs ``rospy`` and ``sensor_msgs`` (not on PyPI: ROS's apt packages
    ``ros-noetic-rospy ros-noetic-sensor-msgs`` are for Ubuntu 20.04's Python 3.8, so for this
    project's Python use RoboStack's conda packages of the same names; see the docs).
    Connect: start ``roscore`` and ``roslaunch allegro_hand_controllers allegro_hand.launch HAND:=right
    CONTROLLER:=pd KEYBOARD:=false`` (JSP_GUI must stay false: it publishes on the same command topic);
    set ``ROS_MASTER_URI`` (and ``ROS_IP``) here.

    Topics (``topic_prefix`` is ``/allegroHand_<NUM>``): ``<prefix>/joint_states`` in,
    ``<prefix>/joint_cmd`` out, both sensor_msgs/JointState. The controllers read the command's
    ``position`` by index (all 16, no ``effort``: with both the node warns and keeps its last torques),
    in allegro_hand_ros's order, which is ``joint_names``.

    What the PD node does that a driver must answer: it applies zero torque (the hand is limp) until
    the first ``joint_cmd`` arrives, so ``connect`` sends the measured position as the first command;
    it publishes positions through its smoothing filter (``f = 0.6 f + 0.198 (q_prev + q)``, a
    steady-state gain of 0.99: a joint at 1.5 rad reads 1.485) and drives that filtered position to the
    command, so reported positions and velocities are divided by ``state_filter_gain`` and commands
    multiplied by it (1.0 for a node without that filter); the filter's lag (two of the node's cycles on
    a ramp) stays. ``effort`` in its states is the commanded torque, not a measurement.
    ``move_to`` interpolates targets at ``command_rate`` Hz at a bounded joint speed (blocking);
    ``hold`` re-sends the last target (a grasp squeezes by aiming inside the object), or the measured
    position before any target.
    """

    joint_names = list(ALLEGRO_JOINT_NAMES)

    def __init__(
        self,
        topic_prefix: str = "/allegroHand_0",
        node_name: str = "unidex_bench",
        connect_timeout: float = 5.0,
        command_rate: float = 50.0,
        state_filter_gain: float = 0.99,
    ):
        if not 0.5 <= float(state_filter_gain) <= 1.0:
            raise ValueError(f"state_filter_gain is the node's steady-state filter gain in [0.5, 1], got {state_filter_gain}")
        self.state_filter_gain = float(state_filter_gain)
        self.topic_prefix = "/" + str(topic_prefix).strip("/")
        self.node_name = str(node_name)
        self.connect_timeout = float(connect_timeout)
        if float(command_rate) <= 0:
            raise ValueError(f"command_rate must be positive, got {command_rate}")
        self.command_rate = float(command_rate)
        self._rospy = None
        self._msg_type = None
        self._pub = None
        self._sub = None
        self._lock = threading.Lock()
        self._state: JointState | None = None
        self._state_error = ""
        self._last_target: np.ndarray | None = None

    @property
    def state_topic(self) -> str:
        return f"{self.topic_prefix}/joint_states"

    @property
    def command_topic(self) -> str:
        return f"{self.topic_prefix}/joint_cmd"

    @property
    def is_connected(self) -> bool:
        return self._pub is not None

    def connect(self) -> None:
        if self.is_connected:
            return
        install = "ROS Noetic's ros-noetic-rospy and ros-noetic-sensor-msgs (apt or RoboStack conda)"
        rospy = import_library("rospy", install)
        rosgraph = import_library("rosgraph", install)
        msg = import_library("sensor_msgs.msg", install)
        if not rosgraph.Master(f"/{self.node_name}").is_online():
            raise DeviceError("no ROS master is reachable: start roscore and set ROS_MASTER_URI (and ROS_IP)")
        if not rospy.core.is_initialized():
            # disable_signals: the deployment loop keeps its own Ctrl-C handling.
            rospy.init_node(self.node_name, anonymous=True, disable_signals=True)
        self._rospy, self._msg_type = rospy, msg.JointState
        self._state, self._state_error = None, ""
        self._pub = rospy.Publisher(self.command_topic, msg.JointState, queue_size=1)
        self._sub = rospy.Subscriber(self.state_topic, msg.JointState, self._on_state, queue_size=1)
        # Wait for the first state and for the controller to subscribe, else the first commands are lost.
        deadline = time.monotonic() + self.connect_timeout
        while time.monotonic() < deadline and (self._state is None or self._pub.get_num_connections() == 0):
            time.sleep(0.02)
        problem = ""
        if self._state is None:
            problem = f"no message on {self.state_topic}" + (f" ({self._state_error})" if self._state_error else "")
        elif self._pub.get_num_connections() == 0:
            problem = f"nobody subscribes to {self.command_topic}"
        if problem:
            self.disconnect()
            raise DeviceError(f"the Allegro hand is not answering within {self.connect_timeout} s: {problem}. "
                              "Is allegro_hand.launch running with this NUM (topic_prefix)?")
        # The PD node holds nothing until its first command: hold where the fingers are.
        self._last_target = None
        self._publish(self.get_state().position)

    def _on_state(self, msg) -> None:
        # Runs in rospy's receive thread.
        arrival = time.monotonic()
        result = joint_message_to_order(msg.name, msg.position, msg.velocity, self.joint_names)
        with self._lock:
            if isinstance(result, str):
                self._state_error = f"{self.state_topic}: {result}"
            else:
                gain = self.state_filter_gain
                self._state = JointState(position=result[0] / gain, velocity=result[1] / gain, timestamp=arrival)
                self._state_error = ""

    def disconnect(self) -> None:
        # rospy cannot shut its node down and init again in one process: only drop the topics.
        for handle in (self._sub, self._pub):
            if handle is not None:
                try:
                    handle.unregister()
                except Exception:
                    pass
        self._pub = self._sub = None

    def get_state(self) -> JointState:
        self._require_connected()
        with self._lock:
            state, error = self._state, self._state_error
        if error:
            raise DeviceError(f"unusable Allegro joint state: {error}")
        if state is None:
            raise DeviceError(f"no Allegro joint state received on {self.state_topic}")
        return state

    def _publish(self, q: np.ndarray) -> None:
        self._last_target = np.array(q, dtype=np.float64)
        msg = self._msg_type()
        msg.header.stamp = self._rospy.Time.now()
        msg.name = list(self.joint_names)
        # The node's PD drives its filtered position (the gain times the real one) to the command.
        msg.position = [float(x) * self.state_filter_gain for x in q]  # no effort: position + effort is refused
        self._pub.publish(msg)

    def send_target(self, q: np.ndarray) -> None:
        self._require_connected()
        self._publish(checked_vector(q, 16, "hand target"))

    def move_to(self, q: np.ndarray, max_speed: float) -> None:
        self._require_connected()
        q = checked_vector(q, 16, "hand target")
        speed = checked_speed(max_speed)
        start = self.get_state().position
        duration = float(np.max(np.abs(q - start))) / speed
        steps = max(1, int(np.ceil(duration * self.command_rate)))
        for k in range(1, steps + 1):
            self._publish(start + (q - start) * (k / steps))
            time.sleep(1.0 / self.command_rate)

    def hold(self) -> None:
        # Keep the last target, not the measured position: a grasp squeezes by aiming inside the object,
        # so re-sending where the fingers are would let a held object slip out.
        self._require_connected()
        self._publish(self._last_target if self._last_target is not None else self.get_state().position)
