"""`saivla` behind LeRobot's async inference stack (issue: deployment, item 2): LeRobot's own `RobotClient` drives the
`saivla_sim` robot through `SaiVLAPolicyServer` over gRPC on loopback, for a bounded number of control steps.

- When the client asks for a chunk only once its queue is empty, the served actions are, step for step, what the
  synchronous `select_action` does on the same robot (same Cerebrum cadence, same executor state).
- With LeRobot's default overlap (a request at half a chunk, `weighted_average` merging), every chunk starts on
  the step after the one the robot reached, the executor continues from that step, and the Cerebrum runs once
  every N · n_action_steps control steps; a second client (`Ready`) starts a fresh episode.
"""

import itertools
import os
import socket
import threading
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.tiny_dataset import make_sim_dataset
from tests.tiny_models import TINY_POLICY_OVERRIDES, save_checkpoint, tiny_config_for

pytestmark = pytest.mark.integration

TASK = "put the red cube into the pot"
FPS = 20
K = TINY_POLICY_OVERRIDES["chunk_size"]
PERIOD = TINY_POLICY_OVERRIDES["cerebrum_interval"] * TINY_POLICY_OVERRIDES["n_action_steps"]  # control steps


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """LeRobot's async modules write logs/ into the working directory when imported: keep them in a temp dir."""
    base = tmp_path_factory.mktemp("async")
    previous = Path.cwd()
    os.chdir(base)
    os.environ.setdefault("MUJOCO_GL", "egl")
    yield base
    os.chdir(previous)


@pytest.fixture(scope="module")
def checkpoint(workdir):
    dataset = make_sim_dataset(workdir / "dataset", suite="put_in_pot", task_id=0, num_episodes=1, episode_length=20,
                               image_size=(32, 32))  # fmt: skip
    return save_checkpoint(tiny_config_for(dataset.meta), dataset.meta, workdir / "checkpoint", seed=3)


@contextmanager
def policy_server():
    from lerobot_saivla.serve import PolicyServerConfig, start_server

    with socket.socket() as probe:  # a free loopback port
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    config = PolicyServerConfig(host="127.0.0.1", port=port, fps=FPS, inference_latency=0.0, obs_queue_timeout=0.5)
    server, servicer = start_server(config)
    try:
        yield port, servicer
    finally:
        servicer.stop()
        server.stop(None)


def run_client(
    port: int, checkpoint: Path, steps: int, threshold: float, aggregate: str
) -> list[tuple[int, np.ndarray]]:
    """Run LeRobot's RobotClient (its action receiver thread and control loop) on the sim robot until it has
    executed ``steps`` actions; returns (timestep, action) of each executed action, in order."""
    from lerobot.async_inference.configs import RobotClientConfig
    from lerobot.async_inference.robot_client import RobotClient

    from lerobot_saivla.recording.config_saivla_sim import SaiVLASimConfig

    class BoundedClient(RobotClient):
        """Stops by itself after ``steps`` actions and remembers what it executed."""

        executed: list[tuple[int, np.ndarray]]  # set before the loop starts

        def _action_tensor_to_action_dict(self, action_tensor):
            self._sent = action_tensor.clone().numpy()
            return super()._action_tensor_to_action_dict(action_tensor)

        def control_loop_action(self, verbose: bool = False):
            performed = super().control_loop_action(verbose)
            self.executed.append((self.latest_action, self._sent))
            if len(self.executed) >= steps:
                self.shutdown_event.set()
            return performed

    config = RobotClientConfig(policy_type="saivla", pretrained_name_or_path=str(checkpoint),
                               robot=SaiVLASimConfig(image_height=32, image_width=32), actions_per_chunk=K, task=TASK,
                               server_address=f"127.0.0.1:{port}", fps=FPS, chunk_size_threshold=threshold,
                               aggregate_fn_name=aggregate)  # fmt: skip
    client = BoundedClient(config)  # connects the robot: its renderer belongs to this thread, like the control loop
    client.executed = []
    assert client.start(), "the client could not reach the policy server"
    receiver = threading.Thread(target=client.receive_actions, daemon=True)
    watchdog = threading.Timer(300, client.shutdown_event.set)  # a stalled run ends, and fails below
    receiver.start()
    watchdog.start()
    try:
        client.control_loop(task=TASK)  # LeRobot's loop, in the main thread as in its async_client
    finally:
        watchdog.cancel()
        client.shutdown_event.set()
        receiver.join(timeout=10)
        client.stop()
    assert len(client.executed) >= steps, f"the client executed only {len(client.executed)} of {steps} actions in 300 s"
    return client.executed


def test_requests_on_empty_queues_serve_exactly_the_synchronous_policy(checkpoint):
    from lerobot.async_inference.helpers import map_robot_keys_to_lerobot_features, raw_observation_to_observation
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_saivla.modeling_saivla import SaiVLAPolicy
    from lerobot_saivla.recording.config_saivla_sim import SaiVLASimConfig
    from lerobot_saivla.recording.saivla_sim import SaiVLASim

    steps = 4 * K
    with policy_server() as (port, servicer):
        executed = run_client(port, checkpoint, steps, threshold=0.0, aggregate="latest_only")
        requests = servicer.session.requests
        cerebrum_calls = servicer.policy.cerebrum_calls
    assert [step for step, _ in executed] == list(range(steps))  # every step once, in order
    assert [request.chunk_start for request in requests] == [0, K, 2 * K, 3 * K]
    assert [request.observation_step for request in requests] == [0, K - 1, 2 * K - 1, 3 * K - 1]
    assert [request.cerebrum_submitted for request in requests] == [start % PERIOD == 0 for start in range(0, steps, K)]
    assert cerebrum_calls == steps // PERIOD

    # The same robot (same scene seed), driven by the synchronous policy in-process on the same inputs.
    policy = SaiVLAPolicy.from_pretrained(checkpoint).eval()
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    robot = SaiVLASim(SaiVLASimConfig(image_height=32, image_width=32))
    robot.connect()
    features = map_robot_keys_to_lerobot_features(robot)
    policy.reset()
    synchronous = []
    try:
        for _, served in executed:
            raw = {**robot.get_observation(), "task": TASK}
            batch = preprocessor(raw_observation_to_observation(raw, features, policy.config.image_features))
            synchronous.append(postprocessor(policy.select_action(batch)).squeeze(0).numpy())
            robot.send_action(dict(zip(robot.action_features, served.tolist(), strict=True)))
    finally:
        robot.disconnect()
    served = np.stack([action for _, action in executed])
    np.testing.assert_allclose(served, np.stack(synchronous), atol=1e-5)
    assert np.abs(np.diff(served, axis=0)).max() > 0  # it moved the robot


def test_overlapping_requests_continue_the_executor_and_keep_the_cerebrum_cadence(checkpoint):
    steps = 6 * K
    with policy_server() as (port, servicer):
        first = run_client(port, checkpoint, steps, threshold=0.5, aggregate="weighted_average")
        first_requests = list(servicer.session.requests)
        second = run_client(port, checkpoint, K, threshold=0.5, aggregate="weighted_average")
        second_requests = list(servicer.session.requests)

    executed_steps = [step for step, _ in first]
    # Every step, in order. LeRobot 0.6.1's client may run a step twice: it marks a step executed only after
    # robot.send_action returns, so a chunk merged meanwhile re-queues it (at most once per chunk received).
    assert executed_steps == sorted(executed_steps) and set(executed_steps) == set(range(executed_steps[-1] + 1))
    assert len(executed_steps) - len(set(executed_steps)) < len(first_requests), executed_steps
    actions = np.stack([action for _, action in first])
    assert np.isfinite(actions).all() and np.abs(np.diff(actions, axis=0)).max() > 0

    assert first_requests[0].chunk_start == 0 and not first_requests[0].resumed
    later = first_requests[1:]
    assert later, "the client asked for one chunk only"
    assert all(request.chunk_start == request.observation_step + 1 and request.resumed for request in later)
    starts = [request.chunk_start for request in first_requests]
    assert any(b - a < K for a, b in itertools.pairwise(starts)), f"no overlapping request: {starts}"
    last_call = None  # the Cerebrum runs once every PERIOD control steps, counted on the chunks' first steps
    for request in first_requests:
        due = last_call is None or request.chunk_start - last_call >= PERIOD
        assert request.cerebrum_submitted == due, (request, last_call)
        last_call = request.chunk_start if due else last_call
        assert request.context_age == request.chunk_start - last_call < PERIOD

    # A new client is a new episode: fresh executor and context, so the same scene gives the same first chunk.
    assert second_requests[0].chunk_start == 0 and second_requests[0].cerebrum_submitted
    assert not second_requests[0].resumed
    torch.testing.assert_close(second_requests[0].actions, first_requests[0].actions)
    np.testing.assert_allclose(second[0][1], first[0][1])


def test_saivla_serve_listens_on_loopback_and_stops_on_interrupt(workdir):
    import signal
    import subprocess
    import sys
    import time

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    saivla = Path(sys.executable).parent / "saivla"
    server = subprocess.Popen([str(saivla), "serve", "--host", "127.0.0.1", "--port", str(port)], cwd=workdir,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and server.poll() is None:
            with socket.socket() as client:
                if client.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.2)
        else:
            pytest.fail(f"saivla serve did not listen on port {port}: {server.communicate(timeout=10)[0][-2000:]}")
        server.send_signal(signal.SIGINT)
        output, _ = server.communicate(timeout=60)
    finally:
        server.kill()
    assert server.returncode == 0, output[-2000:]
    assert f"127.0.0.1:{port}" in output and "stopping the policy server" in output
