"""A copy of a sim env's scene with a visual-only marker sphere at each grasp centre, in the env's current state."""

import mujoco

from lerobot_saivla.envs.tasks import OBJECTS
from lerobot_saivla.robot.model import ARMS, build_bimanual_spec

MARKER_GROUP = 5  # geom group that only the markers use: rendering just this group, nothing occludes them


def marker_scene(env, radius: float):
    """(model, data) of the env's robot and a red cube, with spheres ``<arm>/marker`` at the ``<arm>/tcp`` sites."""
    spec = build_bimanual_spec([OBJECTS["red cube"]], wrist_cameras=False)
    for arm in ARMS:
        spec.body(f"{arm}/hand").add_geom(
            name=f"{arm}/marker", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[radius, 0, 0],
            pos=list(env.model.site_pos[env.index.tcp_sites[arm]]), contype=0, conaffinity=0, rgba=[0, 1, 0, 1],
            group=MARKER_GROUP,
        )  # fmt: skip
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[:] = env.data.qpos
    data.mocap_pos[:] = env.data.mocap_pos
    mujoco.mj_forward(model, data)
    return model, data


def render_marker_segmentation(model, data, height: int, width: int, camera: str = "main"):
    """(H, W, 2) segmentation (object id, object type) of the markers alone."""
    with mujoco.Renderer(model, height, width) as renderer:
        renderer.enable_segmentation_rendering()
        option = mujoco.MjvOption()
        option.geomgroup[:] = 0
        option.geomgroup[MARKER_GROUP] = 1
        renderer.update_scene(data, camera, scene_option=option)
        return renderer.render()
