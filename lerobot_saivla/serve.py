"""`saivla` behind LeRobot's async inference stack (`lerobot.async_inference`: `PolicyServer` ↔ `RobotClient`, gRPC).

LeRobot's client sends an observation whenever its action queue falls to ``chunk_size_threshold`` of a chunk, and
the server answers each with a chunk of actions, which the client merges into its queue (``aggregate_fn``).
`SaiVLAPolicyServer` is LeRobot's server with the policy's state kept per client episode, in control steps:

- **Episode.** A client's `Ready` handshake starts an episode: the policy is reset (executor memory, context,
  Cerebrum cadence). One `RobotClient` run is one episode.
- **Steps.** The client stamps each observation with the timestep t of the last action it executed (0 before
  any). The first chunk of an episode covers steps 0 … K-1; a later one, decoded from the observation after step
  t, covers t+1 … t+K and is stamped so (LeRobot's own server stamps it from t, and the client drops that step).
- **Executor.** The server keeps the executor's state after every step of the chunks it sent; a chunk requested
  after step t continues from the state after step t (the commanded target, hysteresis and EMA of the step the
  robot actually reached) and re-anchors on the measured state as in `select_action`.
- **Cerebrum.** Once every ``cerebrum_interval · n_action_steps`` control steps, counted on the chunks' first
  steps (`ContextSchedule`), whatever the client's request rate; the context is reused in between, and computed in
  the background with ``async_cerebrum``.
- **Requests.** Every observation whose timestep has not been answered yet is decoded (LeRobot's server also drops
  observations within 1 unit of state norm of the last one, which for a robot whose state is in radians or metres
  would drop almost all of them).

The server unpickles what clients send (LeRobot's protocol): bind it to loopback (the default, ``--host=localhost``)
or a trusted network only.

    saivla serve --port=8080 --fps=30
    python -m lerobot.async_inference.robot_client --robot.type=saivla_sim --policy_type=saivla \\
        --pretrained_name_or_path=<checkpoint> --actions_per_chunk=20 --task="put the red cube into the pot"
"""

from __future__ import annotations

import signal
import threading
from concurrent import futures
from dataclasses import dataclass

import torch
from torch import Tensor

try:
    import grpc
    from lerobot.async_inference.configs import PolicyServerConfig
    from lerobot.async_inference.constants import SUPPORTED_POLICIES
    from lerobot.async_inference.helpers import TimedAction, TimedObservation
    from lerobot.async_inference.policy_server import PolicyServer
    from lerobot.transport import services_pb2_grpc
except ImportError as error:  # grpcio is LeRobot's `async` extra
    raise ImportError(
        f"saivla serve needs LeRobot's async inference stack, which failed to import ({error}). "
        "Install it with: pip install 'lerobot[async]'"
    ) from error

from lerobot_saivla.modeling_saivla import SaiVLAPolicy

POLICY_TYPE = "saivla"


@dataclass(frozen=True)
class ChunkRequest:
    """One answered request: the observation's timestep, the first step of the chunk sent, whether the executor
    continued from a kept state, the Cerebrum's context age at the chunk's start, and the decoded chunk (K, D)."""

    observation_step: int
    chunk_start: int
    resumed: bool
    context_age: int
    cerebrum_submitted: bool
    actions: Tensor


class ChunkSession:
    """One client episode of a policy on the server: chunk stamps, the executor's kept states and the Cerebrum
    schedule (see the module docstring). Thread-safe; `requests` logs every answered request."""

    def __init__(self, policy: SaiVLAPolicy) -> None:
        self.policy = policy
        self._lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        with self._lock:
            self.policy.reset()
            self._states: dict[int, dict] = {}  # step → executor state after that step (the last two chunks)
            self.requests: list[ChunkRequest] = []

    @torch.no_grad()
    def chunk(self, batch: dict[str, Tensor], observation_step: int) -> tuple[int, Tensor]:
        """(first step, (1, K, D) actions) for the observation taken after step ``observation_step``."""
        with self._lock:
            policy = self.policy
            executor = policy.executor
            resumed = False
            if not self.requests:
                start = 0
            else:
                start = observation_step + 1
                kept = [step for step in self._states if step <= observation_step]
                if kept:  # the state after the last step the robot executed (or the nearest one before it)
                    executor.restore(self._states[max(kept)])
                    resumed = True
            policy.start_chunk(batch, start)
            steps = policy.config.chunk_size
            actions, states = [], {}
            for offset in range(steps):
                actions.append(executor.step())
                states[start + offset] = executor.snapshot()
            previous = self.requests[-1].chunk_start if self.requests else start
            self._states = {step: state for step, state in self._states.items() if step >= previous} | states
            use = policy.context_schedule.uses[-1]
            chunk = torch.stack(actions, dim=1)  # (1, K, D)
            self.requests.append(
                ChunkRequest(observation_step, start, resumed, use.age, use.submitted, chunk[0].clone())
            )
            return start, chunk


class SaiVLAPolicyServer(PolicyServer):
    """LeRobot's `PolicyServer` that also serves `saivla` (admitted without editing LeRobot's files), with one
    `ChunkSession` per client episode. Other policy types are served exactly as by LeRobot's server."""

    def __init__(self, config: PolicyServerConfig) -> None:
        super().__init__(config)
        if POLICY_TYPE not in SUPPORTED_POLICIES:
            SUPPORTED_POLICIES.append(POLICY_TYPE)  # LeRobot's allow-list, checked by SendPolicyInstructions
        self.session: ChunkSession | None = None
        self._request_step = 0
        self._chunk_start = 0

    def Ready(self, request, context):  # gRPC method names (LeRobot's servicer)
        response = super().Ready(request, context)
        if self.session is not None:
            self.session.reset()  # a new client: a new episode
        return response

    def SendPolicyInstructions(self, request, context):
        response = super().SendPolicyInstructions(request, context)
        is_saivla = self.policy_type == POLICY_TYPE and self.policy is not None
        self.session = ChunkSession(self.policy.eval()) if is_saivla else None
        return response

    def _obs_sanity_checks(self, obs: TimedObservation, previous_obs: TimedObservation) -> bool:
        if self.session is None:
            return super()._obs_sanity_checks(obs, previous_obs)
        with self._predicted_timesteps_lock:
            return obs.get_timestep() not in self._predicted_timesteps

    def _predict_action_chunk(self, observation_t: TimedObservation) -> list[TimedAction]:
        self._request_step = observation_t.get_timestep()
        return super()._predict_action_chunk(observation_t)

    def _get_action_chunk(self, observation: dict[str, Tensor]) -> Tensor:
        if self.session is None:
            return super()._get_action_chunk(observation)
        self._chunk_start, chunk = self.session.chunk(observation, self._request_step)
        return chunk[:, : self.actions_per_chunk, :]

    def _time_action_chunk(self, t_0: float, action_chunk: list[Tensor], i_0: int) -> list[TimedAction]:
        if self.session is None:
            return super()._time_action_chunk(t_0, action_chunk, i_0)
        start = self._chunk_start  # the chunk's first step (LeRobot's server would stamp it i_0)
        return super()._time_action_chunk(t_0 + (start - i_0) * self.config.environment_dt, action_chunk, start)


def start_server(config: PolicyServerConfig, max_workers: int = 4) -> tuple[grpc.Server, SaiVLAPolicyServer]:
    """Start a `SaiVLAPolicyServer` on ``config.host:config.port`` (returns at once; `server.stop(None)` ends it)."""
    servicer = SaiVLAPolicyServer(config)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=max_workers))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
    address = f"{config.host}:{config.port}"
    if server.add_insecure_port(address) == 0:
        raise OSError(f"Could not bind the policy server to {address}: is the port in use? Pass another --port.")
    server.start()
    servicer.logger.info(f"saivla policy server started on {address} (clients' pickles are trusted: loopback only)")
    return server, servicer


def serve(config: PolicyServerConfig) -> None:
    """Run the server until interrupted (the `saivla serve` command). SIGINT is taken over before the server starts,
    so an interrupt that arrives while it starts up (once it listens) still stops it cleanly."""
    interrupted = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda signum, frame: interrupted.set())
    try:
        server, servicer = start_server(config)
        try:
            interrupted.wait()
            servicer.logger.info("Interrupted: stopping the policy server")
        finally:
            servicer.stop()
            server.stop(grace=1.0)
    finally:
        signal.signal(signal.SIGINT, previous)
