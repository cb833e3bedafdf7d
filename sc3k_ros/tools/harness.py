"""One harness for talking to a live keypoint_node over real DDS: the demo, sc3k-bench and the
test suite all use it, so there is one publish-and-wait loop and one DDS set-up.

- `isolate_dds()`: an own ROS_DOMAIN_ID (unless one is set) and localhost-only discovery, so
  parallel runs on one machine or one network never talk to each other.
- `NodeProcess`: keypoint_node as its own process (`python -m sc3k_ros.node.keypoint_node` or an
  installed executable), with parameters, node name, namespace and environment.
- `Client`: an rclpy node that publishes clouds and collects, by the input's frame_id, what
  comes back on `keypoints`, `pose`, `poses` (PoseArray, multi-object input) and
  `/diagnostics`; `exchange()` is the publish-and-wait loop, `stream()` publishes at a rate.
- `LiveNode`: both together in one namespace, a context manager that shuts down cleanly.
- `StampedInbox` + `stream_stamped()`: a camera-like stream that keeps one frame_id (what the
  node's tracking keys on), answers matched by (frame_id, stamp), `pose_with_covariance`
  included; `call_service()` and `set_parameters()` for the node's services and parameters.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from itertools import count
import os
from pathlib import Path
import random
import signal
import subprocess
import sys
import threading
import time

import numpy as np


class NodeExited(RuntimeError):
    """The watched keypoint_node process ended while the client was waiting for it."""


class NotReady(RuntimeError):
    """keypoint_node did not subscribe to cloud_in in time."""


def isolate_dds() -> None:
    """Own DDS domain (kept if ROS_DOMAIN_ID is already set) and localhost-only discovery.
    Must run before rclpy.init() and before any node process is started."""
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(1, 200)))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


def ensure_ros() -> None:
    """isolate_dds() then rclpy.init() once per process (tests share one context)."""
    import rclpy
    isolate_dds()
    if not rclpy.ok():
        rclpy.init()


def shutdown_ros() -> None:
    import rclpy
    if rclpy.ok():
        rclpy.shutdown()


def _param_text(value) -> str:
    """A parameter value as `-p name:=text` wants it (YAML): bools lower case, '' quoted."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str) and value == "":
        return "''"
    return str(value)


def node_command(executable: str | Path | None = None, params: dict | None = None,
                 name: str = "", namespace: str = "", args=()) -> list[str]:
    """argv that starts keypoint_node: the installed executable or this interpreter's module.
    args: further ROS arguments (e.g. "--params-file", path), placed before the -p values,
    which take precedence over params files whatever the order."""
    cmd = [str(executable)] if executable else \
        [sys.executable, "-m", "sc3k_ros.node.keypoint_node"]
    cmd.append("--ros-args")
    cmd += [str(a) for a in args]
    for key, value in (params or {}).items():
        cmd += ["-p", f"{key}:={_param_text(value)}"]
    if name:
        cmd += ["-r", f"__node:={name}"]
    if namespace:
        cmd += ["-r", f"__ns:={namespace}"]
    return cmd


class NodeProcess:
    """keypoint_node started as its own process.

    With capture=True its stdout / stderr are read by two threads as they come, so a node that
    logs a lot never blocks on a full pipe during a long benchmark; `stop()` returns them."""

    def __init__(self, executable: str | Path | None = None, params: dict | None = None,
                 name: str = "", namespace: str = "", env: dict | None = None,
                 capture: bool = True, args=()):
        isolate_dds()
        env = dict(os.environ if env is None else env)
        for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
            env.setdefault(key, os.environ[key])  # a given env still stays in our domain
        self.name = name or "keypoint_node"
        pipe = subprocess.PIPE if capture else None
        self.proc = subprocess.Popen(node_command(executable, params, name, namespace, args),
                                     env=env, stdout=pipe, stderr=pipe, text=True)
        self._out: list[str] = []
        self._err: list[str] = []
        self._readers = [threading.Thread(target=self._drain, args=(stream, sink), daemon=True)
                         for stream, sink in ((self.proc.stdout, self._out),
                                              (self.proc.stderr, self._err)) if stream]
        for t in self._readers:
            t.start()

    @staticmethod
    def _drain(stream, sink: list) -> None:
        for line in stream:
            sink.append(line)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stderr_tail(self, lines: int = 5) -> str:
        return "".join(self._err[-lines:]).strip()

    def wait_logged(self, text: str, timeout: float) -> bool:
        """Wait until the node's stderr (its log) holds text, or it exits, or timeout ->
        whether it does."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and self.alive():
            if text in "".join(self._err):
                return True
            time.sleep(0.1)
        return text in "".join(self._err)

    def rss_mb(self) -> float:
        import psutil
        return psutil.Process(self.proc.pid).memory_info().rss / 2 ** 20

    def stop(self, sig=None, timeout: float = 15.0) -> tuple[int, str, str]:
        """SIGINT (or sig), wait, kill if it hangs. -> (return code, stdout, stderr)."""
        if self.alive():
            self.proc.send_signal(sig or signal.SIGINT)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for t in self._readers:
            t.join(timeout=5.0)
        return self.proc.returncode, "".join(self._out), "".join(self._err)


@dataclass
class Answer:
    """What came back for one published cloud: topic -> message, and the time from the (last)
    publish to the last needed message's arrival."""

    messages: dict
    latency_s: float


@dataclass
class StreamResult:
    """One stream(): when each frame was sent, and the answers on the awaited topic."""

    sent_at: dict = field(default_factory=dict)      # frame_id -> perf_counter at publish
    answers: dict = field(default_factory=dict)      # frame_id -> message
    arrived_at: dict = field(default_factory=dict)   # frame_id -> perf_counter at arrival

    @property
    def sent(self) -> int:
        return len(self.sent_at)

    @property
    def answered(self) -> int:
        return len(self.answers)

    def latencies_s(self) -> list[float]:
        return [self.arrived_at[f] - self.sent_at[f] for f in self.sent_at if f in self.arrived_at]

    def rate_hz(self) -> float:
        """Answers per second over the time from the first publish to the last answer."""
        if not self.arrived_at:
            return 0.0
        return self.answered / (max(self.arrived_at.values()) - min(self.sent_at.values()))


def output_types() -> dict:
    """keypoint_node's output topics -> their message types (imported on first use: this
    module must not load rclpy before isolate_dds has set the environment)."""
    from geometry_msgs.msg import PoseArray, PoseStamped, PoseWithCovarianceStamped
    from sensor_msgs.msg import PointCloud2
    return {"keypoints": PointCloud2, "pose": PoseStamped, "poses": PoseArray,
            "pose_with_covariance": PoseWithCovarianceStamped, "pose_hypotheses": PointCloud2}


def collector(key_of, store: dict, arrived: dict):
    """A subscription callback that keeps each message in store[key_of(msg.header)] and its
    arrival time (perf_counter) in arrived under the same key. The time is taken first, so a
    latency never includes this callback's own work."""
    def on_message(msg):
        now = time.perf_counter()
        key = key_of(msg.header)
        store[key], arrived[key] = msg, now
    return on_message


class Client:
    """An rclpy node that publishes clouds on `cloud_in` and collects the node's outputs by
    the input's frame_id (`keypoints`, `poses` (PoseStamped), `pose_arrays`, `covariances`,
    `hypotheses` (pose_hypotheses), `diagnostics`)."""

    def __init__(self, name: str = "sc3k_client", namespace: str = "",
                 reliable_input: bool = False, node_name: str = "keypoint_node",
                 depth: int | None = None, diagnostics_kept: int = 2000):
        ensure_ros()
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import qos_profile_sensor_data, QoSProfile, QoSReliabilityPolicy
        from sensor_msgs.msg import PointCloud2
        self.node = Node(name, namespace=namespace or None)
        # An own executor: spinning never touches rclpy's global one (or other tests' nodes).
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.node_name = node_name
        self.keypoints: dict = {}
        self.poses: dict = {}          # PoseStamped on `pose`
        self.pose_arrays: dict = {}    # PoseArray on `poses`
        self.covariances: dict = {}    # PoseWithCovarianceStamped on `pose_with_covariance`
        self.hypotheses: dict = {}     # PointCloud2 on `pose_hypotheses`
        self.inbox = {"keypoints": self.keypoints, "pose": self.poses, "poses": self.pose_arrays,
                      "pose_with_covariance": self.covariances,
                      "pose_hypotheses": self.hypotheses}
        # topic -> frame_id -> perf_counter at arrival
        self.arrivals: dict[str, dict[str, float]] = {t: {} for t in self.inbox}
        # /diagnostics is one topic for every node: only those with this node's status are
        # kept and counted, so "a fresh message" means one of this node's.
        self.diagnostics: deque = deque(maxlen=diagnostics_kept)
        self.diagnostics_count = 0  # this node's /diagnostics messages received so far
        self.published = 0
        self.process: NodeProcess | None = None  # watched while waiting, see watch()
        self._frames = count()
        types = output_types()
        for topic in self.inbox:
            self.node.create_subscription(types[topic], topic, collector(
                lambda header: header.frame_id, self.inbox[topic], self.arrivals[topic]), 100)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 50)
        if reliable_input:
            qos = QoSProfile(depth=depth or 1000, reliability=QoSReliabilityPolicy.RELIABLE)
        else:
            qos = qos_profile_sensor_data
        self.pub = self.node.create_publisher(PointCloud2, "cloud_in", qos)

    def _on_diagnostics(self, msg) -> None:
        if any(s.name.startswith(self.node_name + ":") for s in msg.status):
            self.diagnostics.append(msg)
            self.diagnostics_count += 1

    def watch(self, process: NodeProcess) -> None:
        """While waiting, raise NodeExited as soon as this process ends (instead of timing out)."""
        self.process = process

    # --- spinning -------------------------------------------------------------------------
    def _check_process(self) -> None:
        if self.process is not None and not self.process.alive():
            raise NodeExited(f"keypoint_node exited with code {self.process.proc.returncode}: "
                             f"{self.process.stderr_tail() or '(no output)'}")

    def spin(self, seconds: float) -> None:
        """Service callbacks for exactly `seconds` (for windows that are the point of a test)."""
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self.executor.spin_once(timeout_sec=min(0.02, left))

    def spin_until(self, t_perf: float) -> None:
        """Service callbacks until perf_counter() reaches t_perf (stream slots: fine grained)."""
        while (left := t_perf - time.perf_counter()) > 0:
            self.executor.spin_once(timeout_sec=min(0.002, left))

    def wait_for(self, predicate, timeout: float) -> bool:
        """Spin until predicate() is true or timeout seconds pass. -> predicate()."""
        end = time.monotonic() + timeout
        while not predicate():
            self._check_process()
            left = end - time.monotonic()
            if left <= 0:
                return predicate()
            self.executor.spin_once(timeout_sec=min(0.02, left))
        return True

    def wait_for_subscriber(self, timeout: float = 20.0) -> None:
        if not self.wait_for(lambda: self.pub.get_subscription_count() > 0, timeout):
            raise NotReady(f"keypoint_node did not subscribe to cloud_in within {timeout:.0f} s")

    # --- messages -------------------------------------------------------------------------
    def header(self, frame_id: str):
        from std_msgs.msg import Header
        h = Header(frame_id=frame_id)
        h.stamp = self.node.get_clock().now().to_msg()
        return h

    def restamp(self, msg, tag: str):
        """Give msg a fresh unique frame_id (tag_N) and stamp: one cloud can be sent many times."""
        msg.header = self.header(f"{tag}_{next(self._frames)}")
        return msg

    def publish(self, msg) -> None:
        self.pub.publish(msg)
        self.published += 1

    def forget(self, frame: str) -> None:
        """Drop what is stored for frame (long runs would otherwise keep every answer)."""
        for store in (*self.inbox.values(), *self.arrivals.values()):
            store.pop(frame, None)

    def _answered(self, frame: str, need) -> bool:
        return all(frame in self.arrivals[topic] for topic in need)

    def exchange(self, msg, need=("keypoints", "pose"), timeout: float = 30.0,
                 resend_every: float | None = None) -> Answer | None:
        """THE publish-and-wait loop: publish msg, spin until every topic in `need` has answered
        its frame_id. resend_every: publish again after that many seconds without a full answer
        (best-effort input may lose one). -> Answer (latency from the last publish), or None at
        the deadline. The answer stays stored until forget(frame)."""
        frame = msg.header.frame_id
        self.forget(frame)
        deadline = time.monotonic() + timeout
        while True:
            sent = time.perf_counter()
            self.publish(msg)
            wait = deadline - time.monotonic()
            if resend_every is not None:
                wait = min(wait, resend_every)
            if self.wait_for(lambda: self._answered(frame, need), wait):
                return Answer({t: self.inbox[t][frame] for t in need},
                              max(self.arrivals[t][frame] for t in need) - sent)
            if resend_every is None or time.monotonic() >= deadline:
                return None

    def round_trip(self, msg, tag: str, need=("keypoints",), timeout: float = 5.0
                   ) -> Answer | None:
        """One timed exchange of msg under a fresh frame_id, nothing kept afterwards."""
        frame = self.restamp(msg, tag).header.frame_id
        answer = self.exchange(msg, need, timeout)
        self.forget(frame)
        return answer

    def paced(self, count: int, rate_hz: float, send) -> None:
        """The one publish-at-rate loop: send(i) for i < count at most rate_hz, servicing
        callbacks between slots (returns at once for a slot already passed)."""
        start = time.perf_counter()
        for i in range(count):
            self.spin_until(start + i / rate_hz)
            send(i)

    def stream(self, msgs, rate_hz: float, need: str = "keypoints", drain_timeout: float = 3.0,
               on_tick=None) -> StreamResult:
        """Publish msgs (distinct frame_ids) at rate_hz, servicing callbacks between slots, then
        wait until the last one is answered (the node always works on the newest cloud) or
        drain_timeout passes. on_tick(i) runs after the i-th publish (e.g. RSS sampling)."""
        res = StreamResult()

        def send(i):
            res.sent_at[msgs[i].header.frame_id] = time.perf_counter()
            self.publish(msgs[i])
            if on_tick is not None:
                on_tick(i)
        self.paced(len(msgs), rate_hz, send)
        if res.sent_at:
            last = msgs[-1].header.frame_id
            self.wait_for(lambda: self._answered(last, (need,)), drain_timeout)
        for frame in res.sent_at:
            if frame in self.arrivals[need]:
                res.answers[frame] = self.inbox[need][frame]
                res.arrived_at[frame] = self.arrivals[need][frame]
            self.forget(frame)
        return res

    # --- diagnostics ----------------------------------------------------------------------
    def latest_diagnostics(self) -> dict:
        """The newest /diagnostics values of the node this client talks to (name prefix)."""
        for arr in reversed(self.diagnostics):
            for status in arr.status:
                if status.name.startswith(self.node_name):
                    return {kv.key: kv.value for kv in status.values}
        return {}

    def diagnostics_when(self, predicate, timeout: float = 10.0) -> dict:
        """Spin until the latest diagnostics satisfy predicate(dict) (or timeout); -> them."""
        self.wait_for(lambda: predicate(self.latest_diagnostics()), timeout)
        return self.latest_diagnostics()

    def diagnostics_after_all_received(self, timeout: float = 10.0) -> dict:
        """Diagnostics that count every cloud this client published as received (reliable
        input); with lossy input, the newest after timeout."""
        return self.diagnostics_when(
            lambda d: int(d.get("received", -1)) >= self.published, timeout)

    def close(self) -> None:
        self.executor.remove_node(self.node)
        self.executor.shutdown()
        self.node.destroy_node()


class LiveNode:
    """keypoint_node process + a client in its namespace, ready when the node has subscribed.

    reliable_input: the client publishes reliably and the node subscribes reliably (unless
    params say otherwise): with Fast DDS's 512 KB shared-memory segment, best-effort samples
    of 40k+ point clouds travel as UDP fragments and get lost, which would measure the
    transport's losses instead of the node."""

    def __init__(self, params: dict | None = None, executable: str | Path | None = None,
                 name: str = "", namespace: str = "", env: dict | None = None,
                 reliable_input: bool = True, depth: int | None = None,
                 client_name: str = "sc3k_client", capture: bool = True,
                 startup_timeout: float = 60.0, args=()):
        params = dict(params or {})
        if reliable_input:
            params.setdefault("input_reliability", "reliable")
        self.process = NodeProcess(executable, params, name, namespace, env, capture, args)
        try:
            self.client = Client(client_name, namespace, reliable_input,
                                 node_name=name or "keypoint_node", depth=depth)
            self.client.watch(self.process)
            self.client.wait_for_subscriber(startup_timeout)
        except BaseException:
            self.process.stop()
            raise

    def __enter__(self) -> "LiveNode":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> tuple[int, str, str]:
        self.client.close()
        return self.process.stop()


def pose_matrix(pose_msg) -> tuple[np.ndarray, np.ndarray]:
    """PoseStamped (or Pose) -> (R (3, 3), t (3,))."""
    from msg_tools.rotation import quaternion_to_matrix
    pose = getattr(pose_msg, "pose", pose_msg)
    o, p = pose.orientation, pose.position
    return quaternion_to_matrix([o.w, o.x, o.y, o.z]), np.array([p.x, p.y, p.z])


# --- streams that keep one frame_id (tracking), services, parameters ---------------------------
class StampedInbox:
    """What the node answers, keyed by (frame_id, stamp): for a stream that keeps one frame_id,
    as a camera does and as tracking needs (a track is a frame_id's, plus instance), where the
    Client's frame_id-keyed inbox keeps only the newest answer. Subscribes on the client's node
    to `keypoints`, `pose` and `pose_with_covariance` (or the topics given)."""

    def __init__(self, client: Client, topics=("keypoints", "pose", "pose_with_covariance")):
        types = output_types()
        self.messages: dict = {t: {} for t in topics}  # topic -> key -> message
        self.arrived: dict = {t: {} for t in topics}  # topic -> key -> perf_counter
        self.sent_at: dict = {}  # key -> perf_counter at publish (stream_stamped)
        for topic in topics:
            client.node.create_subscription(types[topic], topic, collector(
                self.key, self.messages[topic], self.arrived[topic]), 100)

    @staticmethod
    def key(header) -> tuple:
        return header.frame_id, header.stamp.sec, header.stamp.nanosec

    def get(self, topic: str, header):
        """The message on `topic` answering the cloud with this header, or None."""
        return self.messages[topic].get(self.key(header))

    def has(self, header, need) -> bool:
        return all(self.key(header) in self.messages[t] for t in need)

    def latency_s(self, topic: str, header) -> float | None:
        """Publish (stream_stamped) -> arrival on topic, seconds; None if either is missing."""
        key = self.key(header)
        if key not in self.sent_at or key not in self.arrived[topic]:
            return None
        return self.arrived[topic][key] - self.sent_at[key]

    def clear(self) -> None:
        for store in (*self.messages.values(), *self.arrived.values(), self.sent_at):
            store.clear()


def stream_stamped(client: Client, clouds, frame_id: str, rate_hz: float, inbox: StampedInbox,
                   need=("pose",), drain_timeout: float = 3.0, lockstep: bool = False) -> list:
    """Publish clouds ((N, 3) arrays) as one camera stream: the same frame_id, each stamped
    when it is published, at most rate_hz, servicing callbacks between slots; then wait until
    the last one is answered on every topic in `need` or drain_timeout passes. lockstep: wait
    for each answer (at most drain_timeout) before the next publish, so a loaded machine
    slows the stream down instead of dropping frames (the stamps say when each was sent: the
    node's tracker sees the real spacing). -> the headers sent, in order (answers: inbox)."""
    from msg_tools.builders import xyz_to_cloud
    clouds = list(clouds)
    headers = []

    def send(i):
        msg = xyz_to_cloud(np.asarray(clouds[i], np.float32), client.header(frame_id))
        inbox.sent_at[inbox.key(msg.header)] = time.perf_counter()
        client.publish(msg)
        headers.append(msg.header)
        if lockstep:
            client.wait_for(lambda: inbox.has(msg.header, need), drain_timeout)
    client.paced(len(clouds), rate_hz, send)
    if headers and not lockstep:
        client.wait_for(lambda: inbox.has(headers[-1], need), drain_timeout)
    return headers


def call_service(client: Client, srv_type, service: str, request, timeout: float = 10.0):
    """One service call from the client's node, spinning its executor until the answer.
    -> the response; RuntimeError when the service is missing or silent."""
    srv = client.node.create_client(srv_type, service)
    try:
        if not srv.wait_for_service(timeout_sec=timeout):
            raise RuntimeError(f"service {service} not available within {timeout:.0f} s")
        future = srv.call_async(request)
        if not client.wait_for(future.done, timeout):
            raise RuntimeError(f"service {service} did not answer within {timeout:.0f} s")
        return future.result()
    finally:
        client.node.destroy_client(srv)


def set_parameters(client: Client, node: str, values: dict, timeout: float = 10.0) -> list:
    """Set parameters of a node (its full name, e.g. '/ns/keypoint_node') in one request.
    values: name -> Python value (rclpy infers the type). -> SetParametersResult per value."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter
    request = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg()
                                                for k, v in values.items()])
    return list(call_service(client, SetParameters, f"{node}/set_parameters", request,
                             timeout).results)
