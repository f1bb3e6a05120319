"""Check the bimanual MJCF / MjSpec build against another MuJoCo release (the package allows 3.x and 4.x).

Loads `lerobot_saivla/robot/model.py` by path, so any Python with only `mujoco` and `numpy` can run it — e.g. a venv
with LeRobot's aloha extra, which pins mujoco < 3.9:

    /path/to/other_venv/bin/python scripts/check_model_compat.py
"""

import importlib.util
import sys
from pathlib import Path

import mujoco
import numpy as np

MODEL_PY = Path(__file__).resolve().parents[1] / "lerobot_saivla" / "robot" / "model.py"


def main() -> int:
    spec = importlib.util.spec_from_file_location("saivla_env_model", MODEL_PY)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    objects = [
        module.ObjectSpec("red_cube", "box", (0.02, 0.02, 0.02), (1, 0, 0, 1)),
        module.ObjectSpec("green_cylinder", "cylinder", (0.02, 0.025), (0, 1, 0, 1)),
        module.ObjectSpec("purple_ball", "sphere", (0.022,), (1, 0, 1, 1)),
    ]
    for with_pot, cloth in ((True, None), (False, None), (False, module.ClothSpec())):
        model = module.compile_bimanual_model(objects, wrist_cameras=True, with_pot=with_pot, cloth=cloth)
        data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
        rng = np.random.default_rng(0)
        low, high = model.actuator_ctrlrange.T
        for step in range(500):  # 1 s under pseudo-random control
            if step % 25 == 0:
                data.ctrl[:] = rng.uniform(low, high)
            mujoco.mj_step(model, data)
        warnings = sum(w.number for w in data.warning)
        cameras = [model.camera(i).name for i in range(model.ncam)]
        print(
            f"mujoco {mujoco.__version__}: with_pot={with_pot} cloth={cloth is not None} nq={model.nq} nu={model.nu} "
            f"cameras={cameras}"
        )
        print(f"  warnings after 1 s of random control: {warnings}")
        if warnings or model.nu != 16 or not np.all(np.isfinite(data.qpos)):
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
