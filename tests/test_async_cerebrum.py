"""The asynchronous Cerebrum (issue: deployment, item 3; `lerobot_saivla.schedule`): the next context is computed in
a background thread while the Cerebellum keeps decoding with the last one.

- The schedule counts control steps: one Cerebrum call every N · n_action_steps steps, the first one waited for.
- With a Cerebrum that blocks until released, `select_action` keeps producing control steps (the context ages),
  and adopts the new context at the first chunk start after the release.
- With a background call that finishes at once, the asynchronous policy is the synchronous one, action for action.
"""

import threading

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors

from benchmarks.async_cerebrum import DelayedCerebrum
from lerobot_saivla import SaiVLAConfig
from lerobot_saivla.schedule import ContextSchedule, InlineExecutor
from tests.tiny_dataset import make_tiny_dataset
from tests.tiny_models import TINY_POLICY_OVERRIDES

K = TINY_POLICY_OVERRIDES["n_action_steps"]
PERIOD = TINY_POLICY_OVERRIDES["cerebrum_interval"] * K


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny") / "dataset"
    make_tiny_dataset(root, num_episodes=2, episode_length=24)
    return LeRobotDataset("local/saivla_tiny", root=root)


def _policy(dataset, **overrides):
    torch.manual_seed(0)
    return make_policy(SaiVLAConfig(**{**TINY_POLICY_OVERRIDES, **overrides}), ds_meta=dataset.meta).eval()


def _observations(dataset, policy, count: int) -> list[dict]:
    """``count`` single-frame observations from different frames, so every Cerebrum call sees another image."""
    preprocessor, _ = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    observations = []
    for index in range(count):
        frame = dataset[index % len(dataset)]
        batch = {key: value.unsqueeze(0) for key, value in frame.items() if isinstance(value, torch.Tensor)}
        batch = {key: value for key, value in batch.items() if not key.startswith("action")}
        observations.append(preprocessor({**batch, "task": [frame["task"]]}))
    return observations


def test_the_schedule_counts_control_steps_and_waits_only_for_the_first_context():
    calls = []

    def compute():
        calls.append(len(calls))
        return torch.full((1, 2, 3), float(len(calls)))

    schedule = ContextSchedule(period=8)
    contexts = [schedule.context(step, compute) for step in range(0, 32, 4)]  # chunks of 4 steps
    assert len(calls) == 4 and [use.submitted for use in schedule.uses] == [True, False] * 4
    assert [use.age for use in schedule.uses] == [0, 4] * 4 and contexts[1] is contexts[0]

    gate = threading.Event()

    def blocked():
        gate.wait()
        return torch.ones(1, 2, 3)

    background = ContextSchedule(period=8, asynchronous=True)
    first = background.context(0, lambda: torch.zeros(1, 2, 3))  # the first context is waited for
    assert background.uses[-1] == background.uses[-1].__class__(step=0, age=0, submitted=True, pending=False)
    assert background.context(8, blocked) is first and background.pending  # due: submitted, old context reused
    assert background.context(12, compute) is first and background.uses[-1].age == 12  # not submitted twice
    gate.set()
    assert background.wait(timeout=60)
    adopted = background.context(16, compute)
    assert torch.equal(adopted, torch.ones(1, 2, 3)) and background.uses[-1].age == 8  # computed from step 8
    background.reset()  # an episode reset forgets the context: the next one is waited for again
    assert not background.pending and background.context(0, compute).eq(len(calls)).all()


def test_a_simulated_latency_ages_the_context_deterministically():
    calls = []

    def compute():
        calls.append(len(calls))
        return torch.full((1,), float(len(calls)))

    schedule = ContextSchedule(period=8, asynchronous=True, executor=InlineExecutor(), latency_steps=6)
    for step in range(0, 32, 4):
        schedule.context(step, compute)
    # Computed at 0 (waited for); from 8 on, each call is adopted at the first chunk start ≥ 6 steps after it, when
    # that context is already a period old, so the next call starts at once: contexts 8 or 12 steps old.
    assert [(use.step, use.age, use.submitted) for use in schedule.uses] == [
        (0, 0, True), (4, 4, False), (8, 8, True), (12, 12, False), (16, 8, True), (20, 12, False), (24, 8, True),
        (28, 12, False)]  # fmt: skip
    assert len(calls) == 4


def test_a_failed_background_call_raises_in_the_control_thread():
    gate = threading.Event()

    def broken():
        gate.wait()
        raise RuntimeError("Cerebrum out of memory")

    schedule = ContextSchedule(period=4, asynchronous=True)
    schedule.context(0, lambda: torch.zeros(1))
    schedule.context(4, broken)  # submitted; fails in the background once released
    gate.set()
    schedule.wait(timeout=60)
    with pytest.raises(RuntimeError, match="out of memory"):
        schedule.context(8, broken)


def test_select_action_keeps_decoding_while_the_cerebrum_blocks(dataset):
    policy = _policy(dataset, async_cerebrum=True)
    gate = threading.Event()
    gate.set()
    policy.set_cerebrum(DelayedCerebrum(policy.cerebrum, gate=gate))
    assert not any(key.startswith("cerebrum") for key in policy.state_dict())  # still frozen, outside the checkpoint
    observations = _observations(dataset, policy, 5 * PERIOD)
    policy.reset()
    actions = [policy.select_action(observations[0])]  # step 0: the first context, waited for
    gate.clear()  # every later Cerebrum call now blocks until released

    def control_loop():
        actions.extend(policy.select_action(observation) for observation in observations[1 : 4 * PERIOD])

    loop = threading.Thread(target=control_loop, daemon=True)
    loop.start()
    loop.join(timeout=300)
    stalled = loop.is_alive()
    gate.set()  # release it (also lets a stalled loop finish)
    loop.join(timeout=60)
    assert not stalled, "select_action waited for the blocked Cerebrum"
    assert len(actions) == 4 * PERIOD and all(torch.isfinite(action).all() for action in actions)
    uses = policy.context_schedule.uses
    assert [use.step for use in uses] == list(range(0, 4 * PERIOD, K))
    assert uses[0].submitted and not uses[0].pending
    blocked = [use for use in uses if use.step >= PERIOD]
    assert blocked[0].submitted and all(use.pending and use.age == use.step for use in blocked)  # step 0 context
    assert sum(use.submitted for use in blocked) == 1 and policy.cerebrum_calls == 1

    assert policy.context_schedule.wait(timeout=60)  # released: the call finishes in the background
    gate.clear()  # (the next call blocks again, so what this chunk adopted is known)
    for observation in observations[4 * PERIOD : 4 * PERIOD + K]:
        policy.select_action(observation)
    gate.set()
    adopted = policy.context_schedule.uses[-1]
    assert adopted.step == 4 * PERIOD and adopted.age == 4 * PERIOD - PERIOD  # computed from step PERIOD's frame
    assert adopted.submitted and adopted.pending  # and already a period old: the next call has started
    assert policy.cerebrum_calls >= 2


def test_an_asynchronous_cerebrum_that_finishes_at_once_gives_the_synchronous_actions(dataset):
    synchronous = _policy(dataset)
    asynchronous = _policy(dataset, async_cerebrum=True)
    asynchronous.load_state_dict(synchronous.state_dict())
    asynchronous.context_schedule = ContextSchedule(PERIOD, asynchronous=True, executor=InlineExecutor())
    observations = _observations(dataset, synchronous, 3 * PERIOD)
    for policy in (synchronous, asynchronous):
        policy.reset()
    expected = torch.stack([synchronous.select_action(observation) for observation in observations])
    actions = torch.stack([asynchronous.select_action(observation) for observation in observations])
    torch.testing.assert_close(actions, expected, rtol=0, atol=0)
    assert synchronous.cerebrum_calls == asynchronous.cerebrum_calls == 3
    assert [use.age for use in asynchronous.context_schedule.uses] == [
        use.age for use in synchronous.context_schedule.uses
    ]
    assert expected.diff(dim=0).abs().max() > 0


def test_the_success_only_rerun_refuses_without_a_matching_timing_report(tmp_path):
    """`--success-only` reuses the committed report's Cerebrum call time: without that report, or with one measured
    at another control rate, it refuses with what to run instead (and writes nothing)."""
    import json

    from benchmarks.async_cerebrum import main

    args = ["--success-only", "--output-dir", str(tmp_path), "--success-checkpoint", str(tmp_path / "ckpt")]
    with pytest.raises(SystemExit, match=r"needs the timing report .* run the full benchmark first"):
        main(args)
    (tmp_path / "async_cerebrum.json").write_text(json.dumps({"fps": 10, "cerebrum_2b": {"call_s": 4.0}}))
    with pytest.raises(SystemExit, match="measured at 10 Hz, not --fps 20"):
        main(args)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["async_cerebrum.json"]
