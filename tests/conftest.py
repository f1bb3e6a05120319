"""Test-wide settings: no network, headless MuJoCo, a session-scoped embedded Cerebrum."""

import os

# Set before anything imports huggingface_hub / mujoco: the tests must never reach a hub or a display.
os.environ["HF_HUB_OFFLINE"] = "1"
os.environ["TRANSFORMERS_OFFLINE"] = "1"
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import pytest

from tests.tiny_models import TINY_CEREBRUM_IMAGE_SIZE


@pytest.fixture(scope="session")
def embedded_cerebrum():
    """The shipped tiny Qwen3-VL at a 64x64 input (4 vision tokens per view); loaded once per session."""
    from lerobot_saivla.cerebrum import EMBEDDED_CEREBRUM_ID, FrozenCerebrum

    return FrozenCerebrum(EMBEDDED_CEREBRUM_ID, image_size=TINY_CEREBRUM_IMAGE_SIZE)
