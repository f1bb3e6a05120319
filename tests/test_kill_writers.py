"""``kill -9`` at fixed points of the evaluation and of `lerobot-train`, then resume (issue: crash safety, item 5):
nothing finished is lost or counted twice. The many-kill run at random points is `benchmarks/fault_injection.py`;
these use its trials (the kills of `saivla generate` and `saivla cache build` are in test_generate_kill.py and
test_cache.py)."""

import pytest

from benchmarks.fault_injection import Kill, complete_checkpoints, eval_records, trial_eval, trial_train
from tests.tiny_dataset import make_sim_dataset
from tests.tiny_models import save_checkpoint, tiny_config_for

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("kill") / "dataset"
    return make_sim_dataset(root, suite="move_by_distance", task_id=2, num_episodes=2, episode_length=20,
                            image_size=(32, 32), repo_id="local/fault_injection")  # fmt: skip


def test_an_evaluation_killed_after_its_first_episode_resumes_with_every_episode_once(dataset, tmp_path):
    checkpoint = save_checkpoint(tiny_config_for(dataset.meta), dataset.meta, tmp_path / "checkpoint")
    output = tmp_path / "trial" / "eval"
    kill = trial_eval(tmp_path / "trial", Kill("eval", 0, None), lambda _: len(eval_records(output)) >= 1, checkpoint)
    assert kill.notes == [] and kill.finished_before >= 1  # killed while running, with an episode finished
    assert (kill.lost, kill.double_counted, kill.unclear_failure, kill.orphans) == (0, 0, None, 0)


def test_a_training_killed_after_a_checkpoint_resumes_from_it_and_keeps_it(dataset, tmp_path):
    output = tmp_path / "trial" / "train"
    kill = trial_train(tmp_path / "trial", Kill("lerobot_train", 0, None), lambda _: len(complete_checkpoints(output))
                       >= 1, dataset.root)  # fmt: skip
    assert kill.notes == [] and kill.finished_before >= 1
    assert (kill.lost, kill.double_counted, kill.unclear_failure, kill.orphans) == (0, 0, None, 0)
    assert kill.refusal is None  # resumed, not restarted
