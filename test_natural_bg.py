"""Natural backgrounds (natural_bg.py): the mask, the composite, the video sources and their
splits, and natural runs."""

import math
import pickle
import shutil

import imageio_ffmpeg
import numpy as np
import pytest
from hypothesis import given, strategies as st

import c2rl
import natural_bg

from test_c2rl import main_fails, rows_without_wall, tiny_cfg, train


# --- natural backgrounds (natural_bg.py) ----------------------------------------------------------

def test_one_video_cannot_be_both_the_training_and_the_held_out_split(tmp_path):
    clip = natural_bg.default_clip_paths()[0]
    (tmp_path / "videos").mkdir()
    shutil.copy(clip, tmp_path / "videos" / clip.name)
    with pytest.raises(natural_bg.VideoSourceError, match="holds one video"):
        natural_bg.load_source(tmp_path / "videos", 64, "test", quiet=True)


def write_clip(path, colours, size=64):
    writer = imageio_ffmpeg.write_frames(str(path), (size, size), fps=10, macro_block_size=1, quality=10)
    writer.send(None)
    for c in colours:
        writer.send(np.full((size, size, 3), c, np.uint8).tobytes())
    writer.close()


@given(st.integers(0, 2**31 - 1), st.floats(0, 1))
def test_natural_composite_changes_exactly_the_mask_pixels(seed, p):
    rng = np.random.default_rng(seed)
    frame = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    background = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    mask = rng.random((16, 16)) < p
    before = frame.copy()
    out = natural_bg.composite(frame, mask, background)
    assert out.dtype == np.uint8 and np.array_equal(frame, before)  # pure
    assert np.array_equal(out[~mask], frame[~mask])  # agent pixels byte-identical
    assert np.array_equal(out[mask], background[mask])


@pytest.mark.parametrize("task,fraction", [("reacher_easy", 0.966), ("walker_walk", 0.927)])
def test_natural_mask_covers_the_measured_background_fraction(task, fraction):
    env = c2rl.DMCEnv(task, seed=0, action_repeat=2, time_limit=1000)
    env.reset()
    mask = natural_bg.background_mask(env.env.physics, 64, 64)
    assert mask.dtype == bool and mask.shape == (64, 64)
    assert abs(mask.mean() - fraction) < 0.02


@pytest.mark.parametrize("task", ["reacher_easy", "walker_walk"])
def test_natural_mask_rendered_with_the_envs_own_camera_is_the_one_physics_render_gives(task):
    from dm_control.mujoco.engine import Camera
    env, rng = c2rl.DMCEnv(task, seed=0, action_repeat=2, time_limit=1000, fast_render=True), np.random.default_rng(0)
    env.reset(render=False)
    env.render()  # makes the env's camera
    for _ in range(4):
        env.step(rng.uniform(-1, 1, env.action_dim), render=False)
        mask = natural_bg.background_mask(env.env.physics, 64, 64, 0, env._camera)
        assert np.array_equal(mask, natural_bg.background_mask(env.env.physics, 64, 64))
        assert 0.5 < mask.mean() < 1
        # and its colour frame after a segmentation render is a fresh camera's
        assert np.array_equal(env._camera.render(), Camera(env.env.physics, 64, 64, camera_id=0).render())


def test_natural_default_clips_are_real_video_and_the_same_seed_gives_the_same_frames():
    source = natural_bg.load_source(None, 64, "train", max_frames=50, quiet=True)
    assert len(source.videos) >= 2 and all(v.dtype == np.uint8 and v.shape[1:] == (64, 64, 3) for v in source.videos)
    assert np.diff(source.videos[0].astype(np.int16), axis=0).std() > 1  # moving footage, not a still

    def frames(seed):
        source.reset(np.random.default_rng(seed))
        return np.stack([source.next() for _ in range(5)])
    assert np.array_equal(frames(3), frames(3))
    test = natural_bg.load_source(None, 64, "test", max_frames=5, quiet=True)
    assert not any(np.array_equal(t[0], v[0]) for t in test.videos for v in source.videos)  # held out


def test_natural_playback_advances_one_frame_per_step_and_loops():
    frames = np.arange(3, dtype=np.uint8)[:, None, None, None] * np.ones((1, 4, 4, 3), np.uint8)
    source = natural_bg.VideoSource([frames])
    source.reset(np.random.default_rng(0))
    start = source.t
    seen = [int(source.next()[0, 0, 0]) for _ in range(7)]
    assert seen == [(start + k) % 3 for k in range(7)]
    two = natural_bg.VideoSource([frames, 10 + frames[:2]])  # 3 and 2 frames
    rng, starts = np.random.default_rng(0), set()
    for _ in range(200):
        two.reset(rng)  # each episode: a video and a start frame drawn from the generator it is given
        starts.add(int(two.next()[0, 0, 0]))
    assert starts == {0, 1, 2, 10, 11}


def test_natural_decoding_a_written_clip_round_trips(tmp_path):
    colours = [(200, 30, 30), (30, 200, 30), (30, 30, 200), (220, 220, 40)]
    write_clip(tmp_path / "clip.mp4", colours, size=96)
    frames = natural_bg.decode_video(tmp_path / "clip.mp4", 64, 100)
    assert frames.shape == (4, 64, 64, 3) and frames.dtype == np.uint8  # scaled 96 -> 64 by ffmpeg
    for frame, c in zip(frames, colours):
        assert np.abs(frame.reshape(-1, 3).mean(0) - c).max() < 12


def test_natural_reads_cvrl_arrays_and_uses_the_train_test_split(tmp_path):
    (tmp_path / "train").mkdir(); (tmp_path / "test").mkdir()
    arr = np.random.default_rng(0).integers(0, 256, (2, 5, 3, 32, 32), dtype=np.uint8)  # (V, F, C, H, W)
    np.save(tmp_path / "train" / "a.npy", arr)
    np.savez(tmp_path / "test" / "b.npz", arr[:1])
    train = natural_bg.load_source(tmp_path, 64, "train", quiet=True)
    test = natural_bg.load_source(tmp_path, 64, "test", quiet=True)
    assert len(train.videos) == 2 and len(test.videos) == 1
    assert train.videos[0].shape == (5, 64, 64, 3)
    assert np.array_equal(train.videos[0][0, ::2, ::2], np.moveaxis(arr[0, 0], 0, -1))


def test_natural_split_of_plain_files_is_deterministic_and_disjoint(tmp_path):
    files = [tmp_path / f"v{i}.mp4" for i in range(7)]
    train, test = natural_bg.split_files(files, "train"), natural_bg.split_files(files, "test")
    assert test == [tmp_path / "v4.mp4"] and sorted(train + test) == sorted(files)
    assert natural_bg.split_files(files[::-1], "test") == test


def test_natural_bad_inputs_are_one_clear_error(tmp_path):
    with pytest.raises(natural_bg.VideoSourceError, match="no video"):
        natural_bg.load_source(tmp_path, 64, "train", quiet=True)  # empty
    with open(tmp_path / "natural_train.pkl", "wb") as f:
        pickle.dump(np.zeros((4, 64, 64)), f)
    with pytest.raises(natural_bg.VideoSourceError, match="videos, frames, C, H, W"):
        natural_bg.load_source(tmp_path, 64, "train", quiet=True)
    (tmp_path / "natural_train.pkl").unlink()
    (tmp_path / "broken.mp4").write_bytes(b"not a video")
    write_clip(tmp_path / "z.mp4", [(10, 20, 30)] * 3)  # the held-out split: broken.mp4 is the training one
    with pytest.warns(UserWarning, match="broken.mp4"), pytest.raises(natural_bg.VideoSourceError, match="broken.mp4"):
        natural_bg.load_source(tmp_path, 64, "train", quiet=True)
    for split in ("train", "test"):
        (tmp_path / split).mkdir()
        write_clip(tmp_path / split / "good.mp4", [(10, 20, 30)] * 3)
    (tmp_path / "broken.mp4").rename(tmp_path / "train" / "broken.mp4")
    with pytest.warns(UserWarning, match="broken.mp4"):
        assert len(natural_bg.load_source(tmp_path, 64, "train", quiet=True).videos) == 1


def test_natural_a_video_dir_with_one_split_says_which_is_missing(tmp_path):
    (tmp_path / "train").mkdir()
    write_clip(tmp_path / "train" / "a.mp4", [0, 128, 255])
    with pytest.raises(natural_bg.VideoSourceError, match="has train/ but no test/"):
        natural_bg.load_source(tmp_path, 64, "train", quiet=True)


@pytest.mark.parametrize("setup", ["missing", "empty", "corrupt"])
def test_cli_bad_video_dir_exits_2_and_writes_no_run(tmp_path, setup, capsys):
    d = tmp_path / "videos"
    if setup != "missing":
        d.mkdir()
    if setup == "corrupt":
        (d / "x.mp4").write_bytes(b"\x00" * 100)
    run = tmp_path / "run"
    err = main_fails(["--preset", "tiny", "--background", "natural", "--video-dir", d, "--logdir", run], capsys,
                     "error: ")
    assert str(d) in err  # the directory named, whether the parser or the video loader refused it
    assert not run.exists()


def test_tiny_natural_run_evaluates_on_training_videos_too_without_changing_training(tmp_path):
    kw = dict(background="natural", steps=200, eval_every=200, deterministic=True, threads=1)
    plain, both = tiny_cfg(tmp_path / "a", **kw), tiny_cfg(tmp_path / "b", eval_train_videos=True, **kw)
    plain_logdir, both_logdir = tmp_path / "a" / "run", tmp_path / "b" / "run"
    summary = train(plain, plain_logdir)
    assert summary["env_steps"] >= 200 and math.isfinite(summary["eval_return"])
    train(both, both_logdir)
    rows_a, rows_b = rows_without_wall(plain_logdir), rows_without_wall(both_logdir)
    evals = [r for r in rows_b if "eval_return" in r]
    assert len(evals) == 2 and all(math.isfinite(r["eval_return_train"]) for r in evals)
    assert any("loss_sscl" in r for r in rows_a)  # training rows between them
    # the extra evaluation has its own environment and playback: training is exactly the same
    strip = lambda rows: [{k: v for k, v in r.items() if k != "eval_return_train"} for r in rows]
    assert strip(rows_b) == rows_a


def test_natural_grayscale_float_arrays_one_channel_and_the_size_limits(tmp_path):
    rng = np.random.default_rng(0)
    floats = rng.random((3, 6, 1, 64, 64)).astype(np.float32)  # (V, F, C=1, H, W) in [0, 1]
    np.save(tmp_path / "f.npy", floats)
    videos = natural_bg.load_arrays(tmp_path / "f.npy", 64, max_videos=2, max_frames=4)
    assert len(videos) == 2 and videos[0].shape == (4, 64, 64, 3) and videos[0].dtype == np.uint8
    want = np.clip(floats[0, :4, 0] * 255, 0, 255).astype(np.uint8)  # x 255, one channel -> three
    for c in range(3):
        assert np.array_equal(videos[0][..., c], want)
    colour = rng.integers(0, 256, (1, 2, 8, 8, 3), dtype=np.uint8)
    gray = natural_bg.VideoSource([colour[0]], grayscale=True).videos[0]
    lum = (colour[0] @ np.array([0.299, 0.587, 0.114])).astype(np.uint8)
    assert all(np.array_equal(gray[..., c], lum) for c in range(3))
    np.save(tmp_path / "g.npy", floats)  # a second file: the held-out split
    source = natural_bg.load_source(tmp_path, 64, "train", max_videos=1, max_frames=2, quiet=True)
    assert len(source.videos) == 1 and len(source.videos[0]) == 2


def test_natural_uses_cvrls_file_names_for_the_two_splits(tmp_path):
    arr = lambda v: np.full((1, 2, 3, 64, 64), v, np.uint8)
    for name, value in (("natural_train.pkl", 10), ("natural_valid.pkl", 200), ("other.npy", 99)):
        if name.endswith(".pkl"):
            (tmp_path / name).write_bytes(pickle.dumps(arr(value)))
        else:
            np.save(tmp_path / name, arr(value))
    assert natural_bg.load_source(tmp_path, 64, "train", quiet=True).videos[0].max() == 10
    assert natural_bg.load_source(tmp_path, 64, "test", quiet=True).videos[0].max() == 200


def test_the_preview_checks_its_out_before_any_frame_is_rendered(tmp_path, capsys):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "latest.pt").write_bytes(b"the run's own")
    notes = tmp_path / "notes.png"
    notes.write_text("mine")
    for out, message in ((tmp_path / "x.xyz", "an image is written by its extension"),
                         (run / "strip.png", f"lies in the run directory {run}"),
                         (notes, "exists and is not a PNG")):
        assert natural_bg.main(["--out", str(out), "--steps", "1"]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
    assert notes.read_text() == "mine" and not (run / "strip.png").exists() and not (tmp_path / "x.xyz").exists()


class WritesAFile:
    """A pickle that, loaded with pickle.load, writes a file: what a hostile video folder holds."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.mark.parametrize("name", ["natural_train.pkl", "clips.pkl"])
def test_loading_a_video_folder_runs_no_code_from_its_pickles(name, tmp_path, capsys):
    videos, written = tmp_path / "videos", tmp_path / "written-by-the-pickle"
    held_out = videos / ("natural_valid.pkl" if name == "natural_train.pkl" else "test/clip.pkl")
    held_out.parent.mkdir(parents=True)
    held_out.write_bytes(pickle.dumps(np.zeros((1, 2, 3, 8, 8), np.uint8)))
    train = videos / (name if name == "natural_train.pkl" else f"train/{name}")  # CVRL's names, or any name
    train.parent.mkdir(exist_ok=True)
    train.write_bytes(pickle.dumps([np.zeros((1, 2, 3, 8, 8), np.uint8), WritesAFile(written)]))
    with pytest.raises(natural_bg.VideoSourceError, match=f"{name}: not loaded, it names io.open"):
        natural_bg.load_source(videos, 64, "train", quiet=True)
    err = main_fails(["--preset", "tiny", "--background", "natural", "--video-dir", videos, "--logdir",
                      tmp_path / "run"], capsys, f"{name}: not loaded")
    assert len(err.strip().splitlines()) == 1 and not written.exists() and not (tmp_path / "run").exists()
    for protocol in range(pickle.HIGHEST_PROTOCOL + 1):  # arrays and CVRL's containers still load
        train.write_bytes(pickle.dumps([np.full((2, 3, 8, 8), 7, np.uint8)], protocol=protocol))  # a list of videos
        assert natural_bg.load_source(videos, 64, "train", quiet=True).videos[0].max() == 7


def test_natural_rendered_frames_hold_the_video_pixels_behind_the_agent():
    magenta = np.zeros((3, 64, 64, 3), np.uint8)
    magenta[..., 0], magenta[..., 2] = 255, 255  # a colour no dm_control scene has
    env = c2rl.DMCEnv("walker_walk", seed=0, action_repeat=2, time_limit=100, fast_render=True,
                      background=natural_bg.VideoSource([magenta]))
    frame = env.reset()
    is_video = np.all(frame == magenta[0], -1)
    mask = natural_bg.background_mask(env.env.physics, 64, 64)
    assert np.array_equal(is_video, mask)  # video exactly where the background is
    assert 0.3 < is_video.mean() < 0.99  # and the walker in front of it
    plain = c2rl.DMCEnv("walker_walk", seed=0, action_repeat=2, time_limit=100, fast_render=True).reset()
    assert not np.all(plain == magenta[0], -1).any()
