"""Trial videos (omega_jax.evaluation.video): frames from a recorded trace through mujoco.Renderer, written as GIF. Skipped
where no offscreen GL back end starts (conftest sets MUJOCO_GL=egl)."""

import jax
import numpy as np
import pytest

from omega_jax.evaluation import video
from omega_jax.sim import simulator, worlds

try:
    video.check_renderer()
except RuntimeError as err:
    pytest.skip(str(err), allow_module_level=True)

CFG = video.VideoConfig(width=96, height=64)
YAW0 = np.array([1.0, 0.0, 0.0, 0.0])
YAW90 = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])


@pytest.fixture(scope="module")
def dynamic_world():
    s = simulator.make_sim(simulator.SimConfig(world=worlds.world_config("dynamic")))
    layout = jax.tree.map(lambda a: a[0], simulator.sample_layouts(s, jax.random.key(3), 1))
    return s, layout


def _frames(world, quats, times, captions=None):
    s, layout = world
    pos = np.repeat(np.asarray(layout.start)[None], len(times), 0)
    return video.trial_frames(s, layout, pos, np.asarray(quats), np.zeros(len(times), bool), np.asarray(times, float),
                              CFG, captions)


def test_frames_follow_time_and_pose(dynamic_world):
    frames = _frames(dynamic_world, [YAW0, YAW0, YAW0, YAW90], [0.0, 0.0, 6.0, 0.0])
    assert frames.shape == (4, CFG.height, CFG.width, 3) and frames.dtype == np.uint8
    np.testing.assert_array_equal(frames[0], frames[1])  # same state, same frame
    assert np.any(frames[2] != frames[0])  # the movers have moved
    centre = (slice(CFG.height // 2 - 8, CFG.height // 2 + 8), slice(CFG.width // 2 - 8, CFG.width // 2 + 8))
    # The camera looks at the robot: turning it changes the middle of the frame.
    assert np.abs(frames[3][centre].astype(int) - frames[0][centre]).sum() > 0


def test_captions_mark_only_their_corner(dynamic_world):
    plain, marked = _frames(dynamic_world, [YAW0], [0.0]), _frames(dynamic_world, [YAW0], [0.0], ["t 0.0 s"])
    changed = np.argwhere(np.any(plain[0] != marked[0], axis=-1))
    assert len(changed) and changed[:, 0].max() < 20 and changed[:, 1].max() < CFG.width // 2


def test_gif_round_trip(dynamic_world, tmp_path):
    from PIL import Image

    frames = _frames(dynamic_world, [YAW0, YAW0, YAW90], [0.0, 1.0, 2.0])
    path = video.write_gif(frames, tmp_path / "trial.gif", fps=10)
    with Image.open(path) as gif:
        assert gif.n_frames == 3 and gif.size == (CFG.width, CFG.height) and gif.info["duration"] == 100
    assert not list(tmp_path.glob("*.partial"))


def test_bad_input_is_named(dynamic_world, tmp_path):
    s, layout = dynamic_world
    with pytest.raises(ValueError, match="quat"):
        video.trial_frames(s, layout, np.zeros((2, 3)), np.zeros((3, 4)), np.zeros(2, bool), np.zeros(2), CFG)
    with pytest.raises(ValueError, match="captions"):
        video.trial_frames(s, layout, np.zeros((2, 3)), np.tile(YAW0, (2, 1)), np.zeros(2, bool), np.zeros(2), CFG,
                           ["one"])
    with pytest.raises(ValueError, match="trial.gif"):
        video.write_gif(np.zeros((2, 8, 8)), tmp_path / "trial.gif", fps=10)
    with pytest.raises(ValueError, match="16 pixels"):
        video.VideoConfig(width=8)


def test_path_is_drawn_in_the_colour_of_its_mode(dynamic_world):
    s, layout = dynamic_world
    start = np.asarray(layout.start)
    ahead = np.asarray(layout.goal) - start
    ahead[2] = 0.0
    pos = np.stack([start, start + 1.5 * ahead / np.linalg.norm(ahead)])
    quats, times = np.stack([YAW0, YAW0]), np.zeros(2)
    ground = video.trial_frames(s, layout, pos, quats, np.array([False, False]), times, CFG)[1].astype(int)
    flight = video.trial_frames(s, layout, pos, quats, np.array([False, True]), times, CFG)[1].astype(int)
    path = np.any(ground != flight, axis=-1)
    assert path.sum() > 10
    assert ground[path][:, 1].mean() > ground[path][:, 0].mean()  # green on the ground
    assert flight[path][:, 0].mean() > flight[path][:, 1].mean()  # red in flight
