"""The compiled ``dots_near`` (wmr_hil/vision/dots_kernel.py) against the Python reference, bit for bit.

Reference: ``dots_near_reference``, the implementation the kernel was written from (``test_dots.py``
checks it against ``detect_dots`` and a one-blob-at-a-time reference). Every comparison is bitwise:
uv as 64-bit integers (NaN of the dots not found included), area, side, level. The kernel's own
output is compared whenever it reports DONE, and each test checks that it did for the frames it
should measure, so a fallback to Python cannot hide a divergence.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from wmr_hil.sim_backends.board_renderer import DotBoardRenderer

from tests.sim_backends.scenes import POINTS, POINTS_9, RADIUS, SMALL, VGA
from tests.vision.test_dots import _clutter, _degrade, _poses
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.vision import dot_measurement, dots_kernel
from wmr_hil.vision.dot_blobs import DotDetectorSettings, Dots
from wmr_hil.vision.dot_detection import detect_dots
from wmr_hil.vision.dot_measurement import dots_near, dots_near_reference

DEFAULT = DotDetectorSettings()
SETTINGS = [
    DEFAULT,
    DotDetectorSettings(threshold=100),
    DotDetectorSettings(threshold=200),  # the background (110) is dark too: dots next to a large blob
    DotDetectorSettings(pad=0),  # patches with fewer than 8 board pixels
    DotDetectorSettings(pad=4, min_fill=0.2),
    DotDetectorSettings(border=0, min_area=1, max_aspect=10.0, min_fill=0.0, max_area_fraction=1.0),
]


@pytest.fixture(scope="module")
def kernel():
    measure = dots_kernel.compiled()
    assert measure is not None, "numba is installed: the kernel must build"
    return measure


def _assert_same(got: Dots, want: Dots) -> None:
    assert got.level == want.level
    assert got.uv.dtype == want.uv.dtype and got.uv.shape == want.uv.shape
    np.testing.assert_array_equal(got.uv.view(np.int64), want.uv.view(np.int64))  # NaNs too, bit for bit
    assert got.area.dtype == want.area.dtype and got.side.dtype == want.side.dtype
    np.testing.assert_array_equal(got.area, want.area)
    np.testing.assert_array_equal(got.side, want.side)


def _check(kernel, img, pred, side, s: DotDetectorSettings = DEFAULT, margin: float = 4.0) -> tuple[int, int]:
    """dots_near and the kernel itself (where it measured) against the reference: (status, dots found)."""
    want = dots_near_reference(img, pred, side, s, margin)
    _assert_same(dots_near(img, pred, side, s, margin), want)
    h, w = img.shape
    pred = np.asarray(pred, float).reshape(-1, 2)
    side = np.asarray(side, float).reshape(-1)
    args = (s.min_area, s.max_area_fraction * h * w, s.max_aspect, s.min_fill, s.border, s.pad, margin)
    uv, area, found, status = kernel(img, pred, side, want.level, *args)
    if status == dots_kernel.DONE:
        _assert_same(Dots(uv, area, found, want.level), want)
    else:
        assert status in dots_kernel.NEEDS_PYTHON
    return status, int(np.isfinite(want.uv[:, 0]).sum())


def _rendered(camera, points, noise: float, blur: float, seed: int) -> list[np.ndarray]:
    """A slow approach with a turn (frame to frame), then random poses, degraded."""
    renderer = DotBoardRenderer(camera, points, RADIUS)
    rng = np.random.default_rng(seed)
    poses = [Pose2D(-1.1 + 0.004 * k, 0.15 - 0.002 * k, 0.12 - 0.002 * k) for k in range(12)] + _poses(8, seed)
    return [_degrade(renderer.render(p), noise, blur, rng) for p in poses]


@pytest.mark.parametrize("camera", [VGA, SMALL], ids=["640x480", "260x260"])
@pytest.mark.parametrize("points", [POINTS, POINTS_9], ids=["4 dots", "9 dots"])
@pytest.mark.parametrize(("noise", "blur"), [(0.0, 0.0), (3.0, 0.8), (8.0, 1.5)])
def test_rendered_frames_followed_and_perturbed_are_the_python_dots(kernel, camera, points, noise, blur) -> None:
    """Last frame's dots as predictions (the tracker's way), and this frame's moved by a few px."""
    rng = np.random.default_rng(3)
    frames = _rendered(camera, points, noise, blur, seed=5)
    previous = detect_dots(frames[0])
    found = 0
    for img in frames[1:]:
        full = detect_dots(img)
        perturbed = full.uv + rng.normal(0.0, 2.0, full.uv.shape)
        for pred, side in ((previous.uv, previous.side), (perturbed, full.side), (full.uv, full.side + 3)):
            status, n = _check(kernel, img, pred, side)
            assert status == dots_kernel.DONE
            found += n
        previous = full
    assert found > 2 * 19 * len(points) * 0.8


@pytest.mark.parametrize("s", SETTINGS, ids=lambda s: f"threshold={s.threshold},pad={s.pad},fill={s.min_fill}")
def test_other_settings_are_the_python_dots(kernel, s) -> None:
    rng = np.random.default_rng(4)
    images = _rendered(SMALL, POINTS_9, 3.0, 0.8, seed=6)[::3] + _rendered(VGA, POINTS, 0.0, 0.0, seed=7)[::3]
    images += [_clutter(seed) for seed in range(4)]
    found = 0
    for img in images:
        full = detect_dots(img, s)
        pred = np.vstack([full.uv + rng.normal(0.0, 1.5, full.uv.shape), rng.uniform(0, 200, (4, 2))])
        side = np.concatenate([full.side, rng.integers(3, 12, 4)])
        for margin in (1.0, 4.0, 9.5):
            status, n = _check(kernel, img, pred, side, s, margin)
            assert status == dots_kernel.DONE
            found += n
    assert found > 100


def test_windows_at_the_border_off_any_dot_and_not_finite(kernel) -> None:
    """Windows clipped by the image, predictions on no dot, NaN and inf, tiny and zero sides; integer
    predictions may tie between two blobs (then Python measures: still the same dots)."""
    rng = np.random.default_rng(8)
    img = _rendered(SMALL, POINTS_9, 3.0, 0.8, seed=9)[0]
    for c in [(2, 40), (257, 90), (120, 1), (200, 258), (0, 0), (259, 259)]:  # dots cut by the border
        cv2.circle(img, c, 5, 20, -1)
    h, w = img.shape
    statuses = []
    for _ in range(300):
        k = int(rng.integers(1, 10))
        pred = np.column_stack([rng.uniform(-8, w + 8, k), rng.uniform(-8, h + 8, k)])
        if rng.random() < 0.3:
            pred = np.rint(pred)
        pred[rng.random(k) < 0.15, int(rng.integers(0, 2))] = rng.choice([np.nan, np.inf, -np.inf])
        side = rng.integers(0, 25, k)
        statuses.append(_check(kernel, img, pred, side, margin=float(rng.choice([0.0, 2.0, 4.0, 12.0])))[0])
    for pred in ([(2.0, 40.0)], [(-1.0, -1.0)], [(w - 1.0, h - 1.0)], [(w + 3.0, 50.0)], [(np.nan, 10.0)]):
        statuses.append(_check(kernel, img, pred, [11])[0])
    _check(kernel, img, np.empty((0, 2)), [])
    assert statuses.count(dots_kernel.DONE) > 0.9 * len(statuses)


def _pixels(rows: list[str], dark: int = 20, board: int = 220) -> np.ndarray:
    return np.array([[dark if ch == "#" else board for ch in row] for row in rows], np.uint8)


def test_holes_rings_neighbours_and_merged_blobs(kernel) -> None:
    """The cases where a blob's pixels are not all the dark pixels of its padded box: a ring (its
    hole holds a dot: the reference's filled contour counts it), a C whose opening holds a speck
    (outside the contour: not counted), a ring closed by a diagonal step, specks and a dark field
    next to a dot, two dots merged; each with the prediction on the inner and on the outer blob."""
    img = np.full((90, 140), 220, np.uint8)
    cv2.circle(img, (20, 20), 8, 25, -1)  # a thick ring with a one-pixel dot in its hole
    cv2.circle(img, (20, 20), 3, 220, -1)
    img[20, 20] = 30
    cv2.circle(img, (50, 20), 6, 30, -1)  # a dot with an empty hole
    img[19:22, 49:52] = 220
    cv2.circle(img, (80, 20), 5, 20, -1)  # a dot with specks beside it (within pad: not apart)
    img[12, 80] = img[20, 88] = img[27, 74] = 40
    cv2.circle(img, (110, 20), 5, 20, -1)  # a dot next to a dark field
    img[:, 119:] = 60
    cv2.circle(img, (20, 60), 5, 20, -1)  # two dots merged
    cv2.circle(img, (28, 60), 5, 20, -1)
    c_shape = _pixels(
        [
            "..........",
            ".#######..",
            ".#######..",
            ".##.......",
            ".##...#...",
            ".##.......",
            ".#######..",
            ".#######..",
            "..........",
        ]
    )
    img[50:59, 50:60] = c_shape  # a C with a speck in its opening
    diagonal = _pixels(
        [
            "..........",
            "...####...",
            "..#....#..",
            ".#..#...#.",
            ".#......#.",
            "..#....#..",
            "...####...",
            "..........",
        ]
    )
    img[52:60, 80:90] = diagonal  # a ring closed by diagonal steps, a speck in its hole
    predictions = [(20, 20), (28, 20), (50, 20), (80, 20), (110, 20), (24, 60), (54, 54), (56.2, 54.1)]
    predictions += [(84.4, 55.6), (81.6, 55.5)]
    compared = 0
    for blur in (0.0, 0.6):
        im = cv2.GaussianBlur(img, (0, 0), blur) if blur else img
        for s in (DEFAULT, DotDetectorSettings(min_fill=0.1, max_aspect=5.0), DotDetectorSettings(pad=3)):
            for du, dv in ((0.0, 0.0), (0.3, -0.2), (-1.3, -0.7)):
                pred = [(u + du, v + dv) for u, v in predictions]
                status, n = _check(kernel, im, pred, [17, 17, 13, 11, 11, 19, 10, 10, 10, 10], s)
                assert status == dots_kernel.DONE
                compared += n
    assert compared > 60


def test_blobs_are_the_outer_contours_and_a_blob_has_what_its_filled_contour_holds() -> None:
    """The kernel's pieces, run as plain Python, against OpenCV on random shapes: ``_blobs``' boxes
    are those of findContours(RETR_CCOMP)'s outer contours, and ``_patch_mask`` + ``_claim_holes``
    give each blob the dark pixels of its drawn filled contour (holes, and what is in them)."""
    rng = np.random.default_rng(10)
    holes = 0
    for k in range(200):
        h, w = int(rng.integers(3, 28)), int(rng.integers(3, 28))
        img = np.where(rng.random((h, w)) < rng.uniform(0.02, 0.7), 20, 220).astype(np.uint8)
        for _ in range(k % 2 * int(rng.integers(1, 5))):  # rings, their holes holding specks or not
            centre, radius = (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(2, 8))
            cv2.circle(img, centre, radius, 20, int(rng.integers(1, 3)), lineType=int(rng.choice([4, 8])))
        dark = (img <= 100).astype(np.uint8)
        contours, hierarchy = cv2.findContours(dark * 255, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        outer = [c for c, parent in zip(contours, hierarchy[0, :, 3] if contours else (), strict=True) if parent < 0]
        runs, parent, boxes = np.empty((h * w, 4), np.int64), np.empty(h * w, np.int64), np.empty((h * w, 4), np.int64)
        n, n_runs = dots_kernel._blobs(img, 100, 0, 0, w, h, runs, parent, boxes)
        assert sorted(map(tuple, boxes[:n].tolist())) == sorted(cv2.boundingRect(c) for c in outer)
        mask, stack = np.empty((h, w), np.uint8), np.empty((h * w, 2), np.int64)
        for j, box in enumerate(boxes[:n].tolist()):
            contour = [c for c in outer if cv2.boundingRect(c) == tuple(box)]
            if len(contour) != 1:  # two blobs with one box: which contour is whose is not known here
                continue
            drawn = np.zeros((h, w), np.uint8)
            cv2.drawContours(drawn, contour, 0, 1, thickness=cv2.FILLED)
            x, y, bw, bh = box
            if dots_kernel._patch_mask(img, 100, runs, n_runs, j, 0, 0, 0, 0, w, h, mask):
                dots_kernel._claim_holes(mask, x, y, x + bw, y + bh, stack)
            mine = mask == dots_kernel.MINE
            np.testing.assert_array_equal(mine, (drawn & dark).astype(bool))
            np.testing.assert_array_equal(mask == dots_kernel.BOARD, dark == 0)
            own = sum(c1 - c0 for _, c0, c1, blob in runs[:n_runs].tolist() if blob == j)
            holes += int(mine.sum() > own)
    assert holes > 5  # blobs that took the pixels of blobs in their holes


def test_random_images_are_the_python_dots(kernel) -> None:
    """Noise, speckles, blurred speckles and circles (rings among them) at random settings."""
    rng = np.random.default_rng(11)
    statuses, found = [], 0
    for _ in range(400):
        h, w = int(rng.integers(8, 80)), int(rng.integers(8, 80))
        kind = int(rng.integers(0, 3))
        if kind == 0:
            img = rng.integers(0, 256, (h, w)).astype(np.uint8)
        elif kind == 1:
            img = np.where(rng.random((h, w)) < rng.uniform(0.05, 0.6), rng.integers(0, 60, (h, w)), 220)
            img = cv2.GaussianBlur(img.astype(np.uint8), (0, 0), float(rng.uniform(0.3, 1.2)))
        else:
            img = np.full((h, w), 220, np.uint8)
            for _ in range(int(rng.integers(1, 12))):
                centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
                radius, thickness = int(rng.integers(1, 9)), int(rng.choice([-1, 1, 2]))
                cv2.circle(img, centre, radius, int(rng.integers(0, 120)), thickness)
        s = DotDetectorSettings(
            threshold=int(rng.choice([0, 0, int(rng.integers(1, 256))])),
            min_area=int(rng.integers(1, 8)),
            max_area_fraction=float(rng.choice([0.02, 0.1, 1.0])),
            max_aspect=float(rng.choice([1.0, 2.0, 4.0, 10.0])),
            min_fill=float(rng.choice([0.0, 0.2, 0.4, 0.7])),
            border=int(rng.integers(0, 3)),
            pad=int(rng.integers(0, 5)),
        )
        full = detect_dots(img, s)
        k = int(rng.integers(0, 8))
        pred = np.vstack([np.column_stack([rng.uniform(-5, w + 5, k), rng.uniform(-5, h + 5, k)]), full.uv])
        pred[len(pred) - len(full) :] += rng.normal(0.0, rng.uniform(0.0, 3.0), full.uv.shape)
        side = np.concatenate([rng.integers(1, 15, k), full.side + rng.integers(-2, 3, len(full))])
        status, n = _check(kernel, img, pred, side, s, float(rng.choice([0.5, 2.0, 4.0, 9.0])))
        statuses.append(status)
        found += n if status == dots_kernel.DONE else 0
    assert statuses.count(dots_kernel.DONE) > 0.9 * len(statuses) and found > 500


@settings(max_examples=200, deadline=None)
@given(
    img=hnp.arrays(
        np.uint8,
        st.tuples(st.integers(3, 30), st.integers(3, 30)),
        elements=st.sampled_from([0, 20, 60, 110, 160, 220, 255]),
    ),
    windows=st.lists(
        st.tuples(st.floats(-3, 33, width=32), st.floats(-3, 33, width=32), st.integers(0, 12)), max_size=5
    ),
    pad=st.integers(0, 3),
    threshold=st.sampled_from([0, 50, 120, 200]),
    margin=st.sampled_from([0.0, 1.5, 4.0]),
)
def test_any_image_gives_the_python_dots(kernel, img, windows, pad, threshold, margin) -> None:
    s = DotDetectorSettings(threshold=threshold, pad=pad, min_area=1, min_fill=0.2)
    pred = [(u, v) for u, v, _ in windows]
    _check(kernel, img, np.array(pred, float).reshape(-1, 2), [sd for *_, sd in windows], s, margin)


def test_ties_out_of_range_and_odd_inputs_are_measured_in_python(kernel) -> None:
    """What the kernel hands back: a prediction halfway between two equal blobs (the reference takes
    the first in findContours' order), sides that int() cannot take (the same errors), huge values."""
    img = np.full((40, 60), 220, np.uint8)
    img[18:23, 18:23] = img[18:23, 38:43] = 20  # two equal dots, centres (20, 20) and (40, 20)
    assert _check(kernel, img, [(30.0, 20.0)], [30])[0] == dots_kernel.TIE
    assert _check(kernel, img, [(20.0, 20.0), (1e300, 5.0)], [5, 5])[0] == dots_kernel.OUT_OF_RANGE
    assert _check(kernel, img, [(20.0, 20.0)], [1e16])[0] == dots_kernel.OUT_OF_RANGE
    for side, error in ((np.nan, ValueError), (np.inf, OverflowError)):
        with pytest.raises(error):
            dots_near_reference(img, [(20.0, 20.0)], [side])
        with pytest.raises(error):
            dots_near(img, [(20.0, 20.0)], [side])
    margin = np.float32(4.1)  # another float type: Python's own arithmetic decides the window
    _assert_same(
        dots_near(img, [(20.3, 20.0)], [5], None, margin), dots_near_reference(img, [(20.3, 20.0)], [5], None, margin)
    )


def test_read_only_and_strided_images(kernel) -> None:
    frame = _rendered(VGA, POINTS_9, 3.0, 0.8, seed=12)[4]
    full = detect_dots(frame)
    frame.setflags(write=False)  # a camera buffer
    assert _check(kernel, frame, full.uv, full.side)[0] == dots_kernel.DONE
    wide = np.zeros((frame.shape[0], 2 * frame.shape[1]), np.uint8)
    wide[:, ::2] = frame
    strided = wide[:, ::2]
    assert not strided.flags.c_contiguous
    assert _check(kernel, strided, full.uv, full.side)[0] == dots_kernel.DONE


def test_dots_near_measures_with_the_kernel_unless_wmr_hil_numba_is_0(kernel, monkeypatch) -> None:
    img = _rendered(SMALL, POINTS, 0.0, 0.0, seed=13)[0]
    full = detect_dots(img)
    calls = []
    reference = dot_measurement.dots_near_reference
    monkeypatch.setattr(dot_measurement, "dots_near_reference", lambda *a: calls.append(a) or reference(*a))
    try:
        monkeypatch.setenv("WMR_HIL_NUMBA", "1")
        dot_measurement._dots_kernel.cache_clear()
        assert dot_measurement.warm_up()
        near = dots_near(img, full.uv, full.side)
        assert not calls
        monkeypatch.setenv("WMR_HIL_NUMBA", "0")
        dot_measurement._dots_kernel.cache_clear()
        assert not dot_measurement.warm_up()
        _assert_same(dots_near(img, full.uv, full.side), near)
        assert len(calls) == 2  # warm_up's and this one
    finally:
        monkeypatch.undo()
        dot_measurement._dots_kernel.cache_clear()


def _python(env: dict[str, str], *scripts: str) -> subprocess.CompletedProcess[str]:
    code = "\n".join(["import logging, sys", "logging.basicConfig(level=logging.INFO)", *map(textwrap.dedent, scripts)])
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env={**os.environ, **env}
    )


_RESULT = """
    from wmr_hil.vision.dot_measurement import dots_near, warm_up
    used = warm_up()
    near = dots_near(__import__("numpy").full((30, 30), 200, "uint8"), [(5.0, 5.0)], [3])
    print(used, "numba" in sys.modules, len(near))
"""


def test_wmr_hil_numba_0_never_imports_numba() -> None:
    done = _python({"WMR_HIL_NUMBA": "0"}, _RESULT)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["False", "False", "1"]


@pytest.mark.slow
def test_no_writable_cache_compiles_uncached_with_one_log_line(tmp_path) -> None:
    """numba raises when no cache directory is writable (a read-only install, an unprivileged user):
    here the only locator allowed is NUMBA_CACHE_DIR, and that is a file."""
    blocked = tmp_path / "not-a-directory"
    blocked.write_text("")
    env = {"NUMBA_CACHE_DIR": str(blocked / "numba"), "NUMBA_CACHE_LOCATOR_CLASSES": "UserProvidedCacheLocator"}
    done = _python(env, _RESULT)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["True", "True", "1"]
    assert len([line for line in done.stderr.splitlines() if "dots kernel" in line]) == 1, done.stderr


def test_no_executable_memory_measures_in_python() -> None:
    """systemd's MemoryDenyWriteExecute=yes (every unit in deploy/): no JIT, so the process goes on in
    Python without paying numba's import. Simulated with prctl(PR_SET_MDWE) (Linux >= 6.3)."""
    script = """
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(65, 1, 0, 0, 0) != 0:  # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN
            print("unsupported")
            raise SystemExit
    """
    done = _python({"WMR_HIL_NUMBA": "1"}, script, _RESULT)
    assert done.returncode == 0, done.stderr
    if done.stdout.strip() == "unsupported":
        pytest.skip("this kernel has no PR_SET_MDWE")
    assert done.stdout.split() == ["False", "False", "1"]  # numba not even imported
    assert len([line for line in done.stderr.splitlines() if "no JIT" in line]) == 1, done.stderr
