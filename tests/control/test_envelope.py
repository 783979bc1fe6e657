"""The safety envelope on scripted measurement sequences: each check trips on its own fault, latches,
and holds on what a good approach looks like."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wmr_hil.control.envelope import (
    EnvelopeSettings,
    EnvelopeState,
    EnvelopeView,
    envelope_step,
    second_difference_spread,
    successive_spread,
)
from wmr_hil.errors import ConfigError

DT = 1.0 / 30.0
S = EnvelopeSettings()


def run(views, settings: EnvelopeSettings = S) -> list[str]:
    state = EnvelopeState()
    return [envelope_step(state, settings, v) for v in views]


def first_trip(reasons: list[str]) -> int | None:
    return next((k for k, r in enumerate(reasons) if r), None)


def approach(n: int = 300, d0: float = 0.8, rng: np.random.Generator | None = None, noise: float = 0.0):
    """A good approach: |q|/d* and theta fall smoothly to 0 over n frames, through polar_fov-like modes."""
    rng = rng or np.random.default_rng(0)
    views = []
    for k in range(n):
        f = 1.0 - k / n
        d = d0 * f + noise * rng.normal()
        theta = 0.3 * f + noise * rng.normal()
        mode = "approach" if k < n // 2 else "align"
        views.append(EnvelopeView(k * DT, abs(d), theta, abs(d) / 2 + abs(theta), True, mode))
    return views


def test_a_good_approach_never_trips():
    assert not any(run(approach()))
    # under a view's noise of the default wall at 0.5 px (theta 0.026 rad, |q|/d* 0.026)
    assert not any(run(approach(noise=0.026, rng=np.random.default_rng(1))))


def test_moving_away_past_the_start_plus_the_margin_trips_and_latches():
    views = [EnvelopeView(k * DT, 0.5 + 0.01 * k, 0.0, 0.5, True, "reposition") for k in range(60)]
    reasons = run(views, EnvelopeSettings(stop_time=0.0))
    k = first_trip(reasons)
    # the start: the median of the first 5 views, 0.52; + 0.15 (units of d*) is first exceeded by the
    # median of the newest 5 views (RATE_VIEWS), 0.5 + 0.01 (k - 2), at k = 20
    assert k == 20 and "past the start's 0.520" in reasons[k]
    assert all(r == reasons[k] for r in reasons[k:])  # latched
    # with the time to stop: at 0.3 d*/s and stop_time 1 s the robot runs 0.15 d* more before it stands,
    # so the envelope trips 11 views earlier (as soon as the rate is measured: 2 RATE_VIEWS views
    # spanning RATE_WINDOW / 2)
    early = first_trip(run(views, EnvelopeSettings(stop_time=1.0)))
    assert early is not None and early <= 9


def test_a_noisy_estimate_at_rest_does_not_trip_and_a_noisy_runaway_does():
    # 2 m out under 0.5 px with a held normal a few degrees off, |q|/d* scatters 0.05 d* from view to
    # view: the medians of 3 views made a rate of it and stopped robots standing at their start. The
    # check now asks for DISTANCE_CONFIDENCE standard errors of its own estimate beyond the limit.
    rng = np.random.default_rng(7)
    noise = rng.normal(0.0, 0.05, 300)
    standing = [EnvelopeView(k * DT, 1.0 + noise[k], 0.0, 0.5, True, "approach") for k in range(300)]
    assert not any(run(standing))
    assert first_trip(run(standing, EnvelopeSettings(distance_margin=0.05))) is not None  # without it: trips
    # moving away at 0.5 d*/s under the same noise: stopped before 1.5 margins past the start
    away = [v._replace(distance=v.distance + 0.5 * v.t, law_mode="reposition") for v in standing]
    k = first_trip(run(away))
    assert k is not None and 1.0 + 0.5 * away[k].t < 1.0 + 1.5 * S.distance_margin
    assert second_difference_spread(noise.tolist()) == pytest.approx(0.05, rel=0.15)
    assert second_difference_spread([0.01 * k for k in range(30)]) == pytest.approx(0.0, abs=1e-12)


def test_the_start_distance_is_the_median_of_the_first_views():
    # one wild first view (a flipped decomposition) does not set the start
    views = [EnvelopeView(0.0, 3.0, 0.0, 1.0)] + [EnvelopeView(k * DT, 0.5, 0.0, 1.0) for k in range(1, 10)]
    views += [EnvelopeView(k * DT, 1.0, 0.0, 1.0) for k in range(10, 13)]
    reasons = run(views, EnvelopeSettings(stop_time=0.0))
    assert first_trip(reasons) == 12  # three views at 1.0: the newest 5 views' median is past 0.5 + 0.15


def test_a_mode_that_lasts_trips():
    views = [EnvelopeView(k * DT, 0.5, 0.0, 0.5, True, "reposition") for k in range(round(13 / DT))]
    reasons = run(views)
    k = first_trip(reasons)
    assert k is not None and "law mode reposition" in reasons[k]
    assert views[k].t > S.mode_time and views[k - 1].t <= S.mode_time + DT
    # changing mode restarts the clock
    switching = [v._replace(law_mode="approach" if int(v.t) % 2 else "align") for v in views]
    assert not any(run(switching))


def test_no_progress_trips_a_law_without_modes():
    views = [EnvelopeView(k * DT, 0.5, 0.0, 0.4 + 0.01 * math.sin(k), True, "") for k in range(round(11 / DT))]
    reasons = run(views)
    k = first_trip(reasons)
    assert k is not None and "no progress" in reasons[k] and views[k].t > S.progress_time
    # a slow but steady decrease (10 % every 5 s) is progress
    slow = [v._replace(error=0.4 * 0.9 ** (v.t / 5.0)) for v in views]
    assert not any(run(slow))


def test_a_few_wild_views_do_not_trip_the_spread():
    views = [EnvelopeView(k * DT, 0.5 + (2.0 if k % 10 == 3 else 0.0), 0.0, 0.5, True, "approach") for k in range(60)]
    assert not any(run(views, EnvelopeSettings(distance_margin=5.0)))


def test_an_exploding_estimate_trips():
    # a decomposition flipping between its two candidates: theta jumps by 0.6 rad from view to view
    views = [EnvelopeView(k * DT, 0.5, 0.3 * (-1) ** k, 0.5, True, "approach") for k in range(30)]
    reasons = run(views)
    k = first_trip(reasons)
    assert k is not None and "estimate uncertain" in reasons[k]
    # the law's own standard deviation, when it reports one
    law = [EnvelopeView(k * DT, 0.5, 0.0, 0.5, True, "approach", law_std=0.5) for k in range(3)]
    assert "law std 0.500" in run(law)[0]


def test_the_spread_ignores_a_smooth_turn():
    # turning at 2 rad/s: theta changes 0.067 rad per frame, a successive spread of 0.070 rad, far
    # below the bound (a flipping decomposition's jumps are 0.3-0.6 rad)
    theta = [2.0 * k * DT for k in range(30)]
    assert successive_spread(theta) == pytest.approx(2.0 * DT / (math.sqrt(2.0) * 0.6745))
    views = [EnvelopeView(k * DT, 0.5, theta[k], 0.5, True, "approach") for k in range(30)]
    assert not any(run(views))
    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, 0.1, 2000)
    assert successive_spread(noise.tolist()) == pytest.approx(0.1, rel=0.05)


def test_seen_from_behind_trips_only_when_it_lasts():
    good = [EnvelopeView(k * DT, 0.5, 0.0, 0.5, True, "approach") for k in range(60)]
    # every other view fails the sign checks (noise near H = I): no trip
    flicker = [v._replace(in_front=bool(k % 2)) for k, v in enumerate(good)]
    assert not any(run(flicker))
    behind = [v._replace(in_front=k < 10) for k, v in enumerate(good)]
    reasons = run(behind)
    k = first_trip(reasons)
    assert k is not None and "behind its plane" in reasons[k]
    assert views_apart(behind, 10, k) >= S.behind_time
    # views that measured nothing else (NaN distance) still count for it
    blind = [EnvelopeView(k * DT, math.nan, math.nan, math.nan, False) for k in range(40)]
    assert "behind" in run(blind)[-1]


def views_apart(views, a: int, b: int) -> float:
    return views[b].t - views[a].t


def test_disabled_never_trips():
    views = [EnvelopeView(k * DT, 0.5 + 0.1 * k, 0.0, 0.5, False, "reposition") for k in range(100)]
    assert not any(run(views, EnvelopeSettings(enabled=False)))


@pytest.mark.parametrize(
    ("name", "value"),
    [("distance_margin", 0.0), ("distance_margin", math.nan), ("mode_time", -1.0), ("max_theta_spread", 10.0),
     ("start_views", 0), ("progress_fraction", 1.0), ("behind_time", math.inf)],
)  # fmt: skip
def test_settings_out_of_bounds_are_refused(name, value):
    with pytest.raises(ConfigError, match=f"envelope_{name}"):
        EnvelopeSettings(**{name: value})
