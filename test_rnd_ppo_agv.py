"""Tests for rnd_ppo_agv.py, in the file's order: a spec of what it promises.

Run: python -m pytest -q (everything), or python -m pytest -q -m "not slow" (under a minute).
"""
import contextlib
import dataclasses
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import warnings

import numpy as np
import pymunk
import pytest
import torch
from torch import nn

import rnd_ppo_agv as agv

with warnings.catch_warnings():   # the design card allows no pytest.ini to register it in
    warnings.simplefilter("ignore", pytest.PytestUnknownMarkWarning)
    slow = pytest.mark.slow       # deselect with -m "not slow"
    draws_curves = pytest.mark.draws_curves


@pytest.fixture(autouse=True)
def quick_curves(monkeypatch, request):
    """The training runs of the tests write curves.png without drawing it (a tenth of a second
    each); the curves' own test, marked draws_curves, draws them."""
    if "draws_curves" not in request.keywords:
        monkeypatch.setattr(agv, "plot_curves", lambda rows, path, title: agv.write_atomic(
            path, lambda f: f.write(b"")))

PAPER = {  # Section IV: start, target spots, MaxStep, arena side
    "simple_static": ((-5, -8), [(5, -1.5)], 2000, 20),
    "simple_dynamic": ((-5, -8), [(5, -1.5), (-8, -1.0)], 2000, 20),
    "complex_static": ((-12, -16), [(17, 15)], 3000, 40),
    "complex_dynamic": ((-12, -16), [(15, 2), (15, -17), (-17, 15)], 4000, 40),
}


def open_scene(**kw):
    """A user-built 20 x 20 scene without shelves (straight paths), for scripted episodes."""
    args = dict(name="open", side=20.0, start=(0.0, 0.0), targets=((0.0, 5.0),), shelves=(),
                max_steps=50, ray_length=20.0)
    args.update(kw)
    return agv.Scene(**args)


def drive_to_target(arena, gain=1.0):
    """Proportional controller towards each copy's target: a scripted policy."""
    gap = arena.target_positions - arena.positions
    return np.clip(gain * gap, -1, 1)


# =============================================================================================
# Section II: scenes and shelves (Scene, SCENES)
# =============================================================================================

def test_scenes_match_the_paper():
    assert list(agv.SCENES) == list(PAPER) + ["warehouse_maze"]   # the paper's four, then ours
    for name, (start, targets, max_steps, side) in PAPER.items():
        s = agv.SCENES[name]
        assert s.start == start and list(s.targets) == targets
        assert s.max_steps == max_steps and s.side == side
        bottom, top, left, right = s.boxes[:4]   # walls, inner faces at +-side/2
        h = side / 2
        assert (bottom[3], top[1], left[2], right[0]) == (-h, h, -h, h)
        for wall in (bottom, top):    # they span the whole side, corners included
            assert wall[0] <= -h and wall[2] >= h


def test_dynamic_targets_are_drawn_uniformly_from_the_spots():
    for name in ("simple_dynamic", "complex_dynamic"):
        arena = agv.AGVArena(name, num_envs=300, seed=1)
        counts = {}
        for seed in range(10):
            arena.reset(seed=seed)
            for t in map(tuple, arena.target_positions):
                counts[t] = counts.get(t, 0) + 1
        spots = set(agv.SCENES[name].targets)
        assert set(counts) == spots
        expected = 3000 / len(spots)
        for c in counts.values():  # a 5-sigma band around the uniform count
            assert abs(c - expected) < 5 * math.sqrt(expected)


def segment_blocked(a, b, box, samples=2000):
    t = np.linspace(0, 1, samples)[:, None]
    p = np.array(a) * (1 - t) + np.array(b) * t
    x0, z0, x1, z1 = box
    return bool(((p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > z0) & (p[:, 1] < z1)).any())


@pytest.mark.parametrize("name", list(agv.SCENES))
def test_shelves_block_every_straight_path_and_leave_every_target_reachable(name):
    scene = agv.SCENES[name]
    assert len(scene.shelves) >= (6 if name.startswith("complex") else 3)
    for target in scene.targets:
        # (a) the straight line from the start is blocked by a shelf
        assert any(segment_blocked(scene.start, target, s) for s in scene.shelves), target
    # (b) a path of AGV-clear cells leads from the start to every target
    assert all(map(math.isfinite, agv.route_metres(scene))), f"{name}: a target is unreachable"
    for target in scene.targets:
        # (c) neither start nor target overlaps a shelf
        for shelf in scene.shelves:
            assert agv.box_distance(target, shelf) > agv.TARGET_RADIUS
            assert agv.box_distance(scene.start, shelf) > agv.AGV_RADIUS


def test_the_maze_is_a_long_way_round_that_a_random_policy_never_finishes():
    scene = agv.SCENES["warehouse_maze"]
    # The shortest way (over the flood fill's 10 cm cells, in steps of one cell along x or z)
    # is over twice the straight distance: grow the reachable set from the start, one cell
    # per step, until it touches the target.
    res = 0.1
    moves, (x, z) = agv.reachable_cells(scene, res)
    reachable = moves >= 0
    touch = np.hypot(x - scene.targets[0][0], z - scene.targets[0][1]) <= 1.0
    reach = np.zeros_like(reachable)
    reach[tuple(((np.array(scene.start) + scene.side / 2) / res).astype(int))] = True
    cells = 0
    while not (reach & touch).any():
        grown = reach.copy()
        grown[1:] |= reach[:-1]
        grown[:-1] |= reach[1:]
        grown[:, 1:] |= reach[:, :-1]
        grown[:, :-1] |= reach[:, 1:]
        reach, cells = grown & reachable, cells + 1
    assert cells * res > 2 * math.dist(scene.start, scene.targets[0])
    # and the reward is as sparse as can be: 100 episodes of the untrained policy's noise
    assert agv.random_success(scene, episodes=100) == 0.0


def test_the_shortest_route_counts_decisions_at_top_speed_on_both_axes():
    # In an open arena a decision at full force moves the AGV TOP_SPEED x period x PHYSICS_DT
    # along x and z at once: the route is the larger of |dx| and |dz|, less the touch distance.
    scene = open_scene(start=(-5.0, -8.0), targets=((5.0, -1.5), (-5.0, 2.0)))
    touch = agv.AGV_RADIUS + agv.TARGET_RADIUS
    for period in (1, 2, 5):
        step = agv.TOP_SPEED * period * agv.PHYSICS_DT
        want = [(max(abs(5.0 + 5.0), abs(-1.5 + 8.0)) - touch) / step, (10.0 - touch) / step]
        got = agv.route_decisions(scene, period)
        assert all(w <= g <= w + 0.15 / step + 1 for w, g in zip(want, got)), (period, got, want)
    # a shelf in the way makes it longer; a wall of them, out of reach
    way = dict(start=(-5.0, -8.0), targets=((-5.0, 2.0),))
    around = open_scene(**way, shelves=((-9.0, -3.0, 2.0, -2.0),))
    assert agv.route_decisions(around)[0] > agv.route_decisions(scene)[1] + 5
    cut = open_scene(**way, shelves=((-10.0, -3.0, 10.0, -2.0),))
    assert agv.route_decisions(cut) == [math.inf]


def test_each_scene_is_solvable_at_the_default_period_and_one_whose_route_is_too_long_says_so():
    # 4.8 needs episodes of at most 0.2 x MaxStep + 1 decisions (5 - (length - 1) / MaxStep)
    for scene in agv.SCENES.values():
        limit = agv.solved_limit(scene)
        assert 5 - (limit - 1) / scene.max_steps >= agv.SOLVED_RETURN > 5 - limit / scene.max_steps
        assert np.mean(agv.route_decisions(scene)) <= limit, scene.name
    # the maze with a MaxStep of 500: its route (over 110 decisions) is longer than 101
    short = dataclasses.replace(agv.SCENES["warehouse_maze"], name="short_maze", max_steps=500)
    with pytest.warns(UserWarning, match="4.8 is out of reach"):
        agv.AGVArena(short)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        agv.AGVArena(agv.SCENES["warehouse_maze"])   # at period 5 it is in reach: no warning
    # the study names such a scene, never counting it as a learning failure
    row = dict(scene="short_maze", algo="rnd_ppo", seeds=5, budget=1e6, paper=None, fell=0,
               final_return=-1.0, final_len=500, success=0.0, random=0.0, solved=[None] * 5,
               area=[-1.0] * 5,
               reach=False)
    assert "| out of reach at this period: 0/5 |" in agv.results_markdown([row])
    # and the README's arena table is the code's, at the default period
    assert agv.route_table() in open(README).read()


def test_an_unreachable_target_is_found_and_warned_about():
    # A wall of shelves across the arena cuts the target off: the search must say so.
    scene = open_scene(shelves=((-10.0, 2.0, 10.0, 3.0),))
    with pytest.warns(UserWarning, match="cannot reach target"):
        agv.AGVArena(scene)
    assert agv.route_metres(scene) == (math.inf,)
    # A gap wider than the AGV and the skins on both sides (1 + 2 x 0.11 m) by more than the
    # search's 10 cm cells lets it through; one a little narrower does not.
    width = 2 * (agv.AGV_RADIUS + agv.CONTACT_SKIN)
    for gap, passes in ((width + 0.15, True), (width - 0.05, False)):
        scene = open_scene(shelves=((-10.0, 2.0, -gap / 2, 3.0), (gap / 2, 2.0, 10.0, 3.0)))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            agv.AGVArena(scene)
        assert math.isfinite(agv.route_metres(scene)[0]) == passes and bool(caught) != passes


def test_bad_user_scenes_are_refused_by_the_arena_and_lists_are_welcome():
    arena = lambda **kw: agv.AGVArena(open_scene(**kw))
    with pytest.raises(ValueError, match="overlaps a shelf"):
        arena(shelves=((-1.0, 4.0, 1.0, 6.0),))
    with pytest.raises(ValueError, match="inside the walls"):
        arena(targets=((9.8, 0.0),))
    for bad in (dict(side=math.nan), dict(start=(0.0, math.inf)), dict(targets=((math.nan, 1.0),)),
                dict(shelves=((0.0, 0.0, math.inf, 1.0),)), dict(ray_length=math.inf)):
        with pytest.raises(ValueError, match="finite"):
            arena(**bad)
    for steps in (50.5, 50.0, "50", True):
        with pytest.raises(ValueError, match="max_steps must be an integer"):
            arena(max_steps=steps)
    listed = arena(start=[0.0, 0.0], targets=[[0.0, 5.0]], shelves=[[-1.0, 2.0, 1.0, 3.0]])
    assert listed.scene.targets == ((0.0, 5.0),) and listed.reset()[0].shape == (1, agv.OBS_DIM)


# =============================================================================================
# Section II: physics, targets, episodes and Eq. (2) (AGVArena.step)
# =============================================================================================

def test_agent_is_a_1_kg_ball_of_radius_half_pushed_by_10_N_for_a_tenth_of_a_second():
    # RollerBall's agent (mass 1, force multiplier 10) under ML-Agents' decision period (5
    # physics steps of 0.02 s): one full-force decision from rest gives about 10 N / 1 kg x 0.1 s
    # = 1 m/s, less what the damping takes (a 2 kg body would reach half of that).
    arena = agv.AGVArena(open_scene(start=(0.0, 0.0), targets=((0.0, 8.0),)))
    arena.reset()
    arena.step([[1.0, 0.0]])
    assert 0.85 < arena.velocities[0, 0] < 1.0
    for _ in range(40):       # pushed into the wall at x = 10: it rests 0.5 m (+ skin) from it
        arena.step([[1.0, 0.3]])
    assert 10.0 - arena.positions[0, 0] == pytest.approx(0.5 + agv.CONTACT_SKIN, abs=0.01)
    assert arena.bodies[0].angular_velocity == 0.0   # sliding along a wall does not spin it


def test_full_force_reaches_top_speed_and_actions_are_clipped():
    scene = open_scene(side=200.0, targets=((0.0, 90.0),), max_steps=10_000)
    a, b = agv.AGVArena(scene), agv.AGVArena(scene)
    a.reset(), b.reset()
    for _ in range(100):  # 10 s at full force along +x
        a.step([[1.0, 0.0]])
        b.step([[7.0, 0.0]])  # clipped to 1.0
    assert a.velocities[0, 0] == pytest.approx(4.0, rel=1e-3)   # 4 m/s, the README's
    assert abs(a.velocities[0, 1]) < 1e-12
    np.testing.assert_array_equal(a.positions, b.positions)


def test_one_decision_holds_the_force_for_five_physics_steps():
    arena = agv.AGVArena(open_scene())
    arena.reset()
    arena.step([[0.5, 0.0]])
    v, x = 0.0, 0.0
    for _ in range(5):  # pymunk's integrator: move with v, then damp v and add F/m dt
        x += v * agv.PHYSICS_DT
        v = v * agv.DAMPING ** agv.PHYSICS_DT + 0.5 * agv.FORCE_MAX / agv.AGV_MASS * agv.PHYSICS_DT
    assert arena.positions[0, 0] == pytest.approx(x, rel=1e-9)
    assert arena.velocities[0, 0] == pytest.approx(v, rel=1e-9)


@slow
@pytest.mark.parametrize("name", ["simple_static", "complex_dynamic"])
def test_full_diagonal_forces_never_leave_the_arena_or_sink_into_a_shelf(name):
    # Full force on both axes, each copy holding a direction for ~10 decisions: the AGV reaches
    # TOP_SPEED * sqrt(2) and hits shelf corners head-on. It may dent a box by at most 5 cm
    # (measured at decision boundaries, 3 x 64 copies x ~100k decisions).
    scene, n, worst, fastest = agv.SCENES[name], 64, 0.0, 0.0
    boxes = np.array(scene.shelves)
    for seed in range(3):
        arena = agv.AGVArena(scene, num_envs=n, seed=seed)
        arena.reset()
        rng = np.random.default_rng(seed)
        a = rng.choice([-1.0, 1.0], size=(n, 2))
        for _ in range(100_000 // n + 1):
            turn = rng.random(n) < 0.1
            a[turn] = rng.choice([-1.0, 1.0], size=(turn.sum(), 2))
            arena.step(a)
            p = arena.positions
            fastest = max(fastest, np.hypot(*arena.velocities.T).max())
            assert (np.abs(p) <= scene.side / 2 - agv.AGV_RADIUS + 0.05).all()
            dx = np.maximum(np.maximum(boxes[:, 0] - p[:, None, 0], 0), p[:, None, 0] - boxes[:, 2])
            dz = np.maximum(np.maximum(boxes[:, 1] - p[:, None, 1], 0), p[:, None, 1] - boxes[:, 3])
            worst = max(worst, (agv.AGV_RADIUS - np.hypot(dx, dz)).max())
    assert fastest > 0.99 * math.sqrt(2) * agv.TOP_SPEED   # it did drive diagonally at full speed
    assert worst <= 0.05


def test_scripted_episode_terminates_on_touch_with_eq2_rewards():
    arena = agv.AGVArena(open_scene(max_steps=200))
    obs, _ = arena.reset()
    rewards, steps = [], 0
    while True:
        before = np.linalg.norm(arena.target_positions - arena.positions)
        obs, r, term, trunc, info = arena.step(drive_to_target(arena))
        rewards.append(r[0])
        steps += 1
        if term[0] or trunc[0]:
            break
    assert term[0] and not trunc[0]
    assert before > 1.0                                     # not touching before the last step
    last = info["final_obs"][0]
    # the final obs was taken at the end of the decision, within one decision of travel
    assert np.hypot(last[0] - last[3], last[2] - last[5]) <= 1.0 + agv.TOP_SPEED * 0.1
    assert rewards[-1] == 5.0
    assert rewards[:-1] == [-1.0 / 200] * (steps - 1)
    assert info["episode"]["r"][0] == pytest.approx(5.0 - (steps - 1) / 200)
    assert info["episode"]["l"][0] == steps and info["_episode"][0]
    # same-step auto-reset: the returned obs is the new episode's first
    np.testing.assert_allclose(obs[0, [0, 2]], arena.scene.start)
    np.testing.assert_array_equal(obs[0, 6:8], 0.0)


def test_maxstep_truncates_without_terminating():
    arena = agv.AGVArena(open_scene(max_steps=10))
    arena.reset()
    for k in range(10):
        obs, r, term, trunc, info = arena.step([[0.0, -0.5]])  # away from the target
        assert r[0] == pytest.approx(-0.1) and not term[0]
        assert trunc[0] == (k == 9)
    assert info["_final_obs"][0] and info["episode"]["l"][0] == 10
    assert info["final_obs"][0, 2] < -0.5 and obs[0, 2] == 0.0   # final obs vs new start


def test_one_ray_cast_at_a_restart_sees_what_separate_casts_see():
    # A step in which some copies finish casts the rays of their final obs and of their new
    # episode's first obs in one call: each row must be what observing that copy alone gives.
    arena = agv.AGVArena("complex_dynamic", num_envs=6, seed=3)
    arena.scene = dataclasses.replace(arena.scene, max_steps=4)
    arena.reset()
    before_restart, restart = {}, arena._reset_copies

    def observed_then_restarted(idx):
        before_restart.update(zip(idx, arena._observe(idx)))   # alone, just before the restart
        restart(idx)
    arena._reset_copies = observed_then_restarted
    rng = np.random.default_rng(0)
    for k in range(8):
        before_restart.clear()
        arena.steps[k % 3::3] = 3   # a third of the copies reach MaxStep on this step
        obs, _, _, trunc, info = arena.step(rng.uniform(-1, 1, (6, 2)))
        assert sorted(before_restart) == list(np.flatnonzero(trunc)) and 0 < trunc.sum() < 6
        for i in range(6):
            np.testing.assert_array_equal(obs[i], arena._observe(np.array([i]))[0])
            np.testing.assert_array_equal(info["final_obs"][i],
                                          before_restart[i] if trunc[i] else obs[i])


def test_touch_is_detected_within_a_decision():
    # The agent passes the target tangentially: touching at a physics step in the middle of a
    # decision must count even if the decision ends with the agent already past it.
    scene = open_scene(start=(-5.0, 0.0), targets=((0.0, 0.99),), max_steps=500)
    arena = agv.AGVArena(scene)
    arena.reset()
    done = False
    for _ in range(200):
        _, _, term, _, info = arena.step([[1.0, 0.0]])
        if term[0]:
            done = True
            break
    assert done


# =============================================================================================
# Section II: the 76-float observation and cast_rays
# =============================================================================================

def test_observation_layout_at_the_start():
    arena = agv.AGVArena(open_scene(targets=((0.0, 5.0),), ray_length=8.0))
    obs, _ = arena.reset()
    assert obs.shape == (1, 76) and obs.dtype == np.float32
    np.testing.assert_array_equal(obs[0, :8], [0, 0.5, 0, 0, 0.5, 5, 0, 0])
    rays = obs[0, 8:].reshape(17, 4)
    # heading +z at start: ray 0 (360 sensor) and ray 13 (forward, offset 0) see the target
    for k in (0, 13):
        np.testing.assert_allclose(rays[k], [0, 1, 0, 4.5 / 8], rtol=1e-6)
    # ray 5 points at -z: the wall at 10 m is beyond the 8 m ray: nothing hit
    np.testing.assert_array_equal(rays[5], [0, 0, 1, 1])
    # ray 10 (heading - 60 degrees) would hit the wall x = 10 at 10 / cos(30 deg) > 8: nothing;
    # ray 3 at 90 + 108 = 198 degrees would hit the wall x = -10 at 10 / cos(18 deg) > 8, nothing
    for k in (10, 3):
        np.testing.assert_array_equal(rays[k], [0, 0, 1, 1])


def test_ray_k_points_at_k_times_36_degrees_and_the_forward_rays_20_apart():
    # Section II: 10 rays over 360 degrees (k x 36 from the heading) and 7 over 120 degrees
    # facing forward (-60, -40, ..., 60). A target 15 m away, 1.9 degrees wide, is hit by
    # exactly the rays within 1.9 degrees of its direction (heading +z at the start).
    offsets = [k * 36.0 for k in range(10)] + [-60.0 + 20 * j for j in range(7)]
    for direction in [k * 36.0 for k in range(10)] + [-40.0, 20.0, 60.0]:
        angle = math.radians(90 + direction)
        spot = (15 * math.cos(angle), 15 * math.sin(angle))
        rays = agv.AGVArena(open_scene(side=40.0, targets=(spot,))).reset()[0][0, 8:].reshape(17, 4)
        width = math.degrees(math.asin(agv.TARGET_RADIUS / 15))
        expected = [abs((o - direction + 180) % 360 - 180) < width for o in offsets]
        assert list(rays[:, 1] == 1) == expected, direction
        np.testing.assert_allclose(rays[expected, 3], (15 - agv.TARGET_RADIUS) / 20, rtol=1e-6)


def test_sensors_turn_with_the_heading():
    arena = agv.AGVArena(open_scene(targets=((0.0, 8.0),), max_steps=500))
    arena.reset()
    for _ in range(5):
        obs, *_ = arena.step([[1.0, 0.0]])
    assert arena.headings[0] == pytest.approx(0.0, abs=1e-9)    # moving along +x
    x = arena.positions[0, 0]
    ray0 = obs[0, 8:12]                                          # ray 0 now points along +x
    np.testing.assert_allclose(ray0, [1, 0, 0, (10 - x) / 20], rtol=1e-5)
    for push, turns in ((0.1, True), (0.02, False)):   # 0.05 m/s: slower keeps the heading
        arena.reset()
        arena.step([[0.0, -push]])
        speed = abs(arena.velocities[0, 1])
        assert (speed > 0.05) == turns and (0.06 < speed < 0.2 or speed < 0.04)
        assert arena.headings[0] == pytest.approx(-math.pi / 2 if turns else math.pi / 2)


def reference_space(scene, target):
    """A pymunk space holding the boxes the rays see (no contact skin) and a target sensor."""
    space = pymunk.Space()
    for x0, z0, x1, z1 in scene.boxes:
        box = pymunk.Poly(space.static_body, [(x0, z0), (x1, z0), (x1, z1), (x0, z1)])
        box.collision_type = agv.WALL
        space.add(box)
    circle = pymunk.Circle(space.static_body, agv.TARGET_RADIUS, tuple(target))
    circle.sensor, circle.collision_type = True, agv.TARGET   # pymunk 7 queries see sensors
    space.add(circle)
    return space


def pymunk_ray(space, start, angle, length):
    end = (start[0] + length * math.cos(angle), start[1] + length * math.sin(angle))
    hit = space.segment_query_first(tuple(start), end, 0.0, pymunk.ShapeFilter())
    if hit is None:
        return math.inf, 2
    return hit.alpha * length, {agv.WALL: 0, agv.TARGET: 1}[hit.shape.collision_type]


@pytest.mark.parametrize("name", ["simple_dynamic", "complex_dynamic"])
def test_numpy_rays_match_pymunk_segment_queries(name):
    scene, rng = agv.SCENES[name], np.random.default_rng(4)
    shelves = np.array(scene.shelves)
    poses, seen = 0, set()
    while poses < 300:
        p = rng.uniform(-scene.side / 2 + 0.5, scene.side / 2 - 0.5, 2)
        t = rng.uniform(-scene.side / 2 + 0.5, scene.side / 2 - 0.5, 2)
        if min(agv.box_distance(q, s) for q in (p, t) for s in scene.shelves) < 0.5:
            continue
        if np.hypot(*(p - t)) < 1.0:
            continue
        poses += 1
        space = reference_space(scene, t)
        angles = rng.uniform(-math.pi, math.pi) + agv.RAY_OFFSETS
        dist, kind = agv.cast_rays(p[None], angles[None], scene.side / 2, shelves, t[None],
                                   agv.TARGET_RADIUS, scene.ray_length)
        for k, angle in enumerate(angles):
            d_ref, kind_ref = pymunk_ray(space, p, angle, scene.ray_length)
            assert kind[0, k] == kind_ref
            if kind_ref != 2:
                assert dist[0, k] == pytest.approx(d_ref, abs=1e-4)
            seen.add(kind_ref)
    assert seen == {0, 1, 2}    # walls/shelves, targets and misses were all exercised


def test_observed_rays_match_pymunk_along_random_trajectories():
    arena = agv.AGVArena("complex_dynamic", num_envs=8, seed=5)
    obs, _ = arena.reset()
    rng, L = np.random.default_rng(5), arena.scene.ray_length
    for _ in range(20):
        obs, *_ = arena.step(rng.uniform(-1, 1, (8, 2)))
        for i in range(8):
            space = reference_space(arena.scene, arena.target_positions[i])
            rays = obs[i, 8:].reshape(17, 4)
            for k, angle in enumerate(arena.headings[i] + agv.RAY_OFFSETS):
                d_ref, kind_ref = pymunk_ray(space, arena.positions[i], angle, L)
                assert np.argmax(rays[k, :3]) == kind_ref
                assert rays[k, 3] == pytest.approx(min(d_ref / L, 1.0), abs=1e-4 / L)


# =============================================================================================
# Section II: the vector API, determinism and bad input (AGVArena)
# =============================================================================================

def test_vector_api_shapes_and_state_arrays():
    arena = agv.AGVArena("complex_dynamic", num_envs=5, seed=0)
    obs, info = arena.reset()
    assert obs.shape == (5, 76) and obs.dtype == np.float32 and info == {}
    obs, r, term, trunc, info = arena.step(np.zeros((5, 2)))
    assert r.shape == term.shape == trunc.shape == (5,)
    assert term.dtype == trunc.dtype == bool
    assert info["final_obs"].shape == (5, 76) and info["_final_obs"].shape == (5,)
    for a in (arena.positions, arena.velocities, arena.target_positions):
        assert a.shape == (5, 2)
    assert arena.headings.shape == (5,)


def test_copies_never_interact():
    alone, crowd = agv.AGVArena("simple_static", 1, seed=0), agv.AGVArena("simple_static", 3, 0)
    alone.reset(), crowd.reset()
    rng = np.random.default_rng(0)
    for _ in range(300):
        a = rng.uniform(-1, 1, (3, 2))
        o1, *_ = alone.step(a[:1])
        o3, *_ = crowd.step(a)
        np.testing.assert_allclose(o3[0], o1[0], atol=1e-9)
    assert not np.allclose(crowd.positions[0], crowd.positions[1])


def test_same_seed_is_bit_identical_and_seeds_change_dynamic_targets():
    def run(seed):
        arena = agv.AGVArena("simple_dynamic", num_envs=4, seed=seed)
        obs, _ = arena.reset()
        rng, out, targets = np.random.default_rng(7), [obs], []
        for _ in range(1000):
            obs, *_ = arena.step(rng.uniform(-1.5, 1.5, (4, 2)))
            out.append(obs)
            targets.append(arena.target_positions.copy())
        return np.stack(out), np.stack(targets)
    (o1, t1), (o2, t2) = run(11), run(11)
    assert o1.tobytes() == o2.tobytes() and t1.tobytes() == t2.tobytes()
    draws = [agv.AGVArena("simple_dynamic", 16, seed=s).reset()[0][:, 3:6] for s in (1, 2)]
    assert not np.array_equal(*draws)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="simple_static, simple_dynamic"):
        agv.AGVArena("warehouse")
    arena = agv.AGVArena("simple_static", num_envs=2)
    arena.reset()
    for bad in (np.zeros(2), np.zeros((2, 3)), np.zeros((1, 2)), np.zeros((2, 2, 1))):
        with pytest.raises(ValueError, match="shape"):
            arena.step(bad)
    for value in (np.nan, np.inf, -np.inf):
        with pytest.raises(ValueError, match="NaN or inf"):
            arena.step([[0.0, 0.0], [value, 0.0]])
    with pytest.raises(ValueError, match="num_envs"):
        agv.AGVArena("simple_static", num_envs=0)
    fresh = agv.AGVArena("simple_static", num_envs=2)   # before reset() there is no episode
    with pytest.raises(RuntimeError, match="before reset"):
        fresh.step(np.zeros((2, 2)))


# =============================================================================================
# Benchmark and figures
# =============================================================================================

def test_scene_pictures_show_each_layout(tmp_path):
    import matplotlib.image
    paths = agv.plot_scenes(tmp_path)
    assert sorted(os.path.basename(p) for p in paths) == sorted(
        f"scene_{n}.png" for n in agv.SCENES)
    for p in paths:
        img = matplotlib.image.imread(p)[..., :3]
        assert img.shape[:2] == (660, 572)            # 5.2 x 6.0 inches at 110 dpi
        near = lambda rgb: (np.abs(img - np.array(rgb)).max(-1) < 0.05).sum()
        assert near((1.0, 0.0, 0.0)) > 50              # the red target spot and its ray
        assert near((0.824, 0.706, 0.549)) > 500       # tan shelves
        assert near((0.251, 0.251, 0.251)) > 2000      # dark walls


def test_benchmark_counts_decisions_times_copies_per_second(monkeypatch):
    clock = iter([100.0, 102.0])                       # the timed loop takes 2 "seconds"
    monkeypatch.setattr(agv.time, "perf_counter", lambda: next(clock))
    assert agv.benchmark_env("simple_static", 4, decisions=10) == 10 * 4 / 2.0


def test_the_benchmark_s_profile_patches_nothing_and_its_shares_nest(tmp_path):
    before = {name: getattr(agv, name) for name in ("collect", "train_predictor", "ppo_update")}
    step, log = agv.AGVArena.step, agv.RunFiles.log
    cfg = agv.Config(**{**TINY, "total_timesteps": 64 + 3 * 128})
    shares = agv.profile_shares(cfg)
    assert {name: getattr(agv, name) for name in before} == before
    assert agv.AGVArena.step is step and agv.RunFiles.log is log
    assert 0 < shares["  of it, the env: AGVArena.step"] < shares["line 5: collect"] < 1
    assert 0 < shares["lines 17-20: ppo_update"] < 1 and 0 < shares["run files: RunFiles.log"] < 1
    assert sum(v for k, v in shares.items() if not k.startswith(" ")) < 1


# =============================================================================================
# The learner: Section III and Algorithm 1
# =============================================================================================
TINY = dict(num_envs=4, num_steps=32, batch_size=64, warmup_steps=64, hidden=32, rnd_hidden=16,
            rnd_k=8)


def tiny_config(tmp_path, **kw):
    return agv.Config(**{**TINY, "total_timesteps": 4 * 32 * 3, "out": str(tmp_path), **kw})


def test_gae_matches_a_plain_loop_and_known_numbers():
    # known numbers, one env, gamma 0.5, lambda 1, V = 0: A_t = r_t + 0.5 A_t+1 (+ bootstrap)
    r, v, zero = np.ones((3, 1)), np.zeros((3, 1)), np.zeros((3, 1), bool)
    end = np.array([[False], [False], [True]])
    v_next = np.array([[0.0], [0.0], [10.0]])
    adv, ret = agv.gae(r, v, v_next, zero, end, 0.5, 1.0)           # truncated: bootstrap 10
    np.testing.assert_allclose(adv[:, 0], [3.0, 4.0, 6.0])
    adv, _ = agv.gae(r, v, v_next, end, end, 0.5, 1.0)             # terminated: no future
    np.testing.assert_allclose(adv[:, 0], [1.75, 1.5, 1.0])
    # random numbers against the textbook double sum, episode ends included
    rng = np.random.default_rng(0)
    T, N, g, lam = 7, 3, 0.9, 0.8
    r, v, v_next = rng.normal(size=(3, T, N))
    term = rng.random((T, N)) < 0.2
    done = term | (rng.random((T, N)) < 0.2)
    adv, ret = agv.gae(r, v, v_next, term, done, g, lam)
    for n in range(N):
        for t in range(T):
            total, k = 0.0, t
            while True:
                delta = r[k, n] + g * v_next[k, n] * (1 - term[k, n]) - v[k, n]
                total += (g * lam) ** (k - t) * delta
                if done[k, n] or k == T - 1:
                    break
                k += 1
            assert adv[t, n] == pytest.approx(total)
    np.testing.assert_allclose(ret, adv + v)


def test_clipped_loss_by_hand():
    ratios = torch.tensor([1.5, 0.5, 1.1])
    adv = torch.tensor([1.0, -1.0, 2.0])
    logp_old = torch.tensor([-1.0, -2.0, -0.5])
    # by hand, eps 0.2: min(1.5, 1.2) * 1 = 1.2; min(-0.5, -0.8) = -0.8; min(2.2, 2.2) = 2.2
    loss = agv.ppo_loss(logp_old + ratios.log(), logp_old, adv, 0.2)
    assert loss.item() == pytest.approx(-(1.2 - 0.8 + 2.2) / 3, rel=1e-6)


def test_line_19_s_loss_is_policy_plus_value_minus_entropy_plus_bounds_term_by_term():
    cfg = agv.Config(vf_coef=0.3, ent_coef=0.07, bound_coef=0.9, clip_eps=0.2)
    agent, _ = agv.make_networks(dataclasses.replace(cfg, hidden=16))   # two value heads
    with torch.no_grad():
        agent.actor[-1].bias.fill_(1.2)   # means outside the box: a bounds penalty
    g = torch.Generator().manual_seed(0)
    mb = dict(s_hat=torch.randn(6, agv.OBS_DIM, generator=g), a=torch.randn(6, 2, generator=g),
              logp=torch.randn(6, generator=g) - 3, adv=torch.randn(6, generator=g),
              ret=torch.randn(6, 2, generator=g))
    loss, terms = agv.total_loss(agent, mb, cfg, cfg.clip_eps, cfg.ent_coef)
    with torch.no_grad():
        mu, std = agent.actor(mb["s_hat"]), agent.std()
        # the Gaussian's log-density and entropy written out (the code takes torch's Normal)
        logp = (-0.5 * ((mb["a"] - mu) / std) ** 2 - std.log() - 0.5 * math.log(2 * math.pi)
                ).sum(-1)
        ratio = (logp - mb["logp"]).exp()
        policy = -torch.minimum(ratio * mb["adv"], ratio.clamp(0.8, 1.2) * mb["adv"]).mean()
        value = 0.5 * ((agent.critic(mb["s_hat"]) - mb["ret"]) ** 2).sum(1).mean()   # heads
        entropy = (0.5 + 0.5 * math.log(2 * math.pi) + std.log()).sum()
        bounds = ((mu.abs() - 1).clamp(min=0) ** 2).sum(1).mean()
    assert bounds > 0
    for name, by_hand in (("policy_loss", policy), ("value_loss", value), ("entropy", entropy)):
        torch.testing.assert_close(terms[name].detach(), by_hand, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(loss.detach(), policy + 0.3 * value - 0.07 * entropy + 0.9 * bounds,
                               rtol=1e-5, atol=1e-6)


def test_rnd_reward_falls_on_a_repeated_observation_and_stays_high_on_unseen_ones():
    torch.manual_seed(0)
    rnd = agv.RND()
    opt = torch.optim.Adam(rnd.f_hat.parameters(), lr=1e-3)
    seen, unseen = torch.randn(64, agv.OBS_DIM), torch.randn(64, agv.OBS_DIM) + 3.0
    before = rnd.r_i(seen).mean().item()
    f_before = [p.clone() for p in rnd.f.parameters()]
    for _ in range(200):
        loss = rnd.r_i(seen).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = rnd.r_i(seen).mean().item()
    assert after < 0.1 * before
    assert rnd.r_i(unseen).mean().item() > 5 * after
    assert all(torch.equal(a, b) for a, b in zip(f_before, rnd.f.parameters()))


def test_rnd_on_position_sees_only_where_the_agv_and_its_target_are():
    torch.manual_seed(0)
    rnd, whole = agv.RND(inputs="position"), agv.RND()
    s = torch.randn(8, agv.OBS_DIM)
    rays_changed, moved, target_moved = s.clone(), s.clone(), s.clone()
    rays_changed[:, [1, 4]] += 1.0                # the constant heights
    rays_changed[:, 6:] += 1.0                    # velocity and every ray feature
    moved[:, 0] += 1.0                            # the AGV's x
    target_moved[:, 5] += 1.0                     # the target's z
    assert torch.equal(rnd.r_i(s), rnd.r_i(rays_changed))
    assert not torch.equal(rnd.r_i(s), rnd.r_i(moved))
    assert not torch.equal(rnd.r_i(s), rnd.r_i(target_moved))
    assert not torch.equal(whole.r_i(s), whole.r_i(rays_changed))   # the paper's sees them all
    assert rnd.f[0].in_features == 4 and whole.f[0].in_features == agv.OBS_DIM


def test_eq3_r_i_is_the_squared_norm_of_the_predictor_s_error():
    rnd = agv.RND(hidden=16, k=8)
    s = torch.randn(5, agv.OBS_DIM)
    with torch.no_grad():
        gap = rnd.f_hat(s) - rnd.f(s)
        by_hand = torch.tensor([sum(float(x) ** 2 for x in row) for row in gap])   # over k = 8
        torch.testing.assert_close(rnd.r_i(s), by_hand)


def test_normalised_observations_lie_in_minus_5_to_5(tmp_path):
    norm = agv.RunningMeanStd(3)
    norm.update(np.random.default_rng(0).normal(size=(1000, 3)))
    out = norm.normalise(np.array([[100.0, -100.0, 0.5]]))
    assert out[0, 0] == 5.0 and out[0, 1] == -5.0 and abs(out[0, 2] - 0.5) < 0.1
    record = next(agv.train(tiny_config(tmp_path)))   # what the policy saw in line 5
    assert np.abs(record["s_hat"]).max() <= 5.0 and (np.abs(record["s_hat"]) == 5.0).any()


def test_normaliser_matches_numpy():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=(n, 5)) for n in (10, 1, 37, 200)]
    rms = agv.RunningMeanStd(5)
    for b in batches:
        rms.update(b)
    allx = np.concatenate(batches)
    np.testing.assert_allclose(rms.mean, allx.mean(0), rtol=1e-6)
    np.testing.assert_allclose(rms.var, allx.var(0), rtol=1e-4)
    z = rms.normalise(allx)
    assert z.dtype == np.float32 and np.abs(z).max() <= agv.OBS_CLIP
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-3)


def test_a_windowed_normaliser_follows_a_fading_stream_and_the_whole_run_one_does_not():
    """Novelty fades: r_i falls a hundredfold. Over the whole run the scale stays near the early
    values, so r_i_hat fades with it; over a window the scale follows r_i down."""
    rng = np.random.default_rng(2)
    whole, windowed = agv.RunningMeanStd(), agv.RunningMeanStd(window=10 * 1024)
    for level in [100.0] * 20 + [1.0] * 200:     # 20 iterations of 1024 loud, then quiet ones
        x = rng.normal(0.0, level, 1024)
        whole.update(x)
        windowed.update(x)
    assert np.sqrt(whole.var) > 25           # still about a third of the early spread
    assert 0.8 < np.sqrt(windowed.var) < 1.25   # about the late spread
    assert windowed.count == 10 * 1024


def test_reward_normaliser_divides_by_the_std_of_discounted_returns():
    rng = np.random.default_rng(1)
    r = rng.normal(size=(50, 3))
    norm = agv.RewardNormaliser(3, gamma=0.9)
    norm.update(r)
    out = norm.normalise(r)
    ret, returns = np.zeros(3), []
    for row in r:
        ret = 0.9 * ret + row
        returns.append(ret)
    np.testing.assert_allclose(out, r / np.std(returns), rtol=1e-3)


def test_numpy_actor_is_the_torch_actor_and_refuses_a_layer_it_cannot_mirror():
    # Line 5 decides in numpy (numpy_actor): the actor's own mean, to float32 rounding, read
    # from whatever layers the actor holds; a layer it has no numpy twin for is refused.
    torch.manual_seed(0)
    s = torch.randn(4000, agv.OBS_DIM)
    for act in (nn.Tanh, nn.ReLU):
        actor = agv.MLP([agv.OBS_DIM, 32, 32, 2], act=act)
        with torch.no_grad():
            actor[-1].weight.mul_(100)   # a mean well away from 0
            np.testing.assert_allclose(agv.numpy_actor(actor)(s.numpy()), actor(s).numpy(),
                                       rtol=1e-4, atol=1e-4)
    with pytest.raises(TypeError, match="cannot mirror a LayerNorm"):
        agv.numpy_actor(nn.Sequential(nn.Linear(agv.OBS_DIM, 8), nn.LayerNorm(8)))


def test_line_5_stores_the_unclipped_sample_of_the_capped_std_and_its_log_prob(tmp_path):
    # Eq. (5)'s ratio needs the action the policy drew: samples outside [-1, 1] are stored as
    # drawn (the env clips its copy), with the std cap applied and torch's log-prob of them.
    agent, _ = agv.make_networks(agv.Config(std_max=1.0))
    with torch.no_grad():
        agent.log_std.copy_(torch.tensor([0.7, -1.2]))   # the first std above the cap of 1
    arena, obs_norm = agv.AGVArena("simple_static", 16, seed=0), agv.RunningMeanStd(agv.OBS_DIM)
    batch, _ = agv.collect(arena, agent, obs_norm, arena.reset()[0], np.random.default_rng(0), 64)
    a = torch.as_tensor(batch["a"].reshape(-1, 2))
    with torch.no_grad():
        mu = agent.actor(torch.as_tensor(batch["s_hat"].reshape(-1, agv.OBS_DIM)))
    assert (a.abs() > 1).any()
    z = (a - mu) / torch.tensor([1.0, math.exp(-1.2)])   # standard normal if the std is capped
    assert (z.mean(0).abs() < 0.1).all() and ((z.std(0) - 1).abs() < 0.1).all()
    logp = torch.distributions.Normal(mu, torch.tensor([1.0, math.exp(-1.2)])).log_prob(a).sum(-1)
    torch.testing.assert_close(torch.as_tensor(batch["logp"].reshape(-1)), logp, rtol=1e-5,
                               atol=1e-5)


def test_checkpoint_holds_exactly_what_training_ended_with(tmp_path, monkeypatch):
    live, real = {}, agv.train

    def keep_state(*args):   # the objects train() itself trains
        for record in real(*args):
            live.update(record["state"])
            yield record
    monkeypatch.setattr(agv, "train", keep_state)
    cfg = tiny_config(tmp_path, total_timesteps=64 + 2 * 128)
    out = agv.run(cfg, quiet=True)
    cfg2, scene, agent, rnd, obs_norm = agv.load_policy(os.path.join(out, "model.pt"))
    assert cfg2 == cfg and scene == agv.SCENES[cfg.scene]
    for loaded, trained in ((agent, live["agent"]), (rnd, live["rnd"])):
        for (name, p), q in zip(loaded.state_dict().items(), trained.state_dict().values()):
            assert torch.equal(p, q), name
    np.testing.assert_array_equal(obs_norm.mean, live["obs_norm"].mean)
    np.testing.assert_array_equal(obs_norm.var, live["obs_norm"].var)
    ckpt = torch.load(os.path.join(out, "model.pt"), weights_only=True)
    assert ckpt["global_step"] == 64 + 2 * 128
    for name in ("opt", "rnd_opt"):   # the optimisers' moments too, for --resume
        trained = list(live[name].state_dict()["state"].values())
        saved = list(ckpt[name]["state"].values())
        assert len(saved) == len(trained) > 0 and saved[0]["step"] == trained[0]["step"] > 0
        for x, y in zip(saved, trained):
            assert torch.equal(x["exp_avg"], y["exp_avg"])
            assert torch.equal(x["exp_avg_sq"], y["exp_avg_sq"])
    e1, e2 = (agv.evaluate(os.path.join(out, "model.pt"), episodes=3) for _ in range(2))
    for p1, p2 in zip(e1["paths"], e2["paths"]):
        np.testing.assert_array_equal(p1, p2)


def test_resume_continues_the_step_count_optimiser_and_normalisers(tmp_path):
    cfg = tiny_config(tmp_path, total_timesteps=64 + 2 * 128)
    out = agv.run(cfg, quiet=True)
    first = torch.load(os.path.join(out, "model.pt"), weights_only=True)
    agv.run(agv.Config(**{**dataclasses.asdict(cfg), "total_timesteps": 64 + 4 * 128}),
              resume=os.path.join(out, "model.pt"), quiet=True)
    second = torch.load(os.path.join(out, "model.pt"), weights_only=True)
    rows = agv.read_metrics(os.path.join(out, "metrics.csv"))
    assert [r["global_step"] for r in rows] == [64 + k * 128 for k in range(1, 5)]
    assert second["global_step"] == 64 + 4 * 128
    step = lambda ckpt: ckpt["opt"]["state"][0]["step"].item()   # Adam's step count
    assert step(second) == step(first) + 2 * cfg.epochs * 2   # 2 minibatches per epoch
    assert second["obs_norm"]["count"] == pytest.approx(first["obs_norm"]["count"] + 2 * 128)


def test_ppo_leaves_the_predictor_untouched_and_rnd_ppo_never_trains_f(tmp_path):
    for algo in ("ppo", "rnd_ppo"):
        fresh_agent, fresh_rnd = agv.make_networks(tiny_config(tmp_path, algo=algo))
        out = agv.run(tiny_config(tmp_path / algo, algo=algo), quiet=True)
        rnd = torch.load(os.path.join(out, "model.pt"), weights_only=True)["rnd"]
        for name, p in fresh_rnd.state_dict().items():
            same = torch.equal(p, rnd[name])
            if name.startswith("f."):
                assert same, f"{algo} changed the fixed target network f ({name})"
            elif algo == "ppo":
                assert same, f"ppo trained the predictor ({name})"
        if algo == "rnd_ppo":
            assert any(not torch.equal(p, rnd[n]) for n, p in fresh_rnd.state_dict().items()
                       if n.startswith("f_hat."))


def test_rnd_input_and_r_i_window_reach_the_networks_and_line_13(tmp_path):
    """The two switches the sweeps tried act in train(): RND's first layer takes the 4 position
    columns, and line 13's statistics stop counting at the window (the default's 10,240 is
    longer than this run, so it counts every iteration)."""
    t_m = TINY["num_envs"] * TINY["num_steps"]
    out = agv.run(tiny_config(tmp_path / "switched", rnd_input="position", r_i_window=t_m),
                    quiet=True)
    ckpt = torch.load(os.path.join(out, "model.pt"), weights_only=True)
    assert ckpt["rnd"]["f.0.weight"].shape[1] == ckpt["rnd"]["f_hat.0.weight"].shape[1] == 4
    assert ckpt["r_i_norm"]["rms"]["count"] == t_m
    out = agv.run(tiny_config(tmp_path / "defaults"), quiet=True)
    ckpt = torch.load(os.path.join(out, "model.pt"), weights_only=True)
    assert ckpt["rnd"]["f.0.weight"].shape[1] == agv.OBS_DIM
    assert ckpt["r_i_norm"]["rms"]["count"] > 2 * t_m      # every iteration's T_m counted


def test_two_value_heads_end_r_e_s_return_at_a_touch_and_run_r_i_s_on(tmp_path, monkeypatch):
    """value_heads 2 (the RND paper's and ML-Agents' way): line 16 runs GAE once per reward
    stream. r_e's stream terminates at a touch; r_i's never does (at every episode end it is
    bootstrapped from V_i(final obs)), and Eq. (6) gets the sum of the two advantages."""
    near = agv.Scene("near", 10.0, (-1.05, 0.0), ((0.0, 0.0),), (), 40, 10.0)   # touched often
    monkeypatch.setitem(agv.SCENES, "near", near)
    calls, seen = [], []
    real_gae, real_loss = agv.gae, agv.ppo_loss
    monkeypatch.setattr(agv, "gae", lambda *a: calls.append((a, real_gae(*a))) or calls[-1][1])
    monkeypatch.setattr(agv, "ppo_loss", lambda lp, old, adv, eps: seen.append(adv.clone())
                        or real_loss(lp, old, adv, eps))
    cfg = tiny_config(tmp_path, scene="near", value_heads=2, total_timesteps=64 + 128)
    out = agv.run(cfg, quiet=True)
    assert len(calls) == 2   # one iteration: r_e's stream, then r_i's
    (r_e, v_e, v_e_next, term_e, done_e, *_), (adv_e, _) = calls[0]
    (r_i, v_i, v_i_next, term_i, done_i, *_), (adv_i, _) = calls[1]
    assert term_e.any() and (r_e == cfg.alpha * agv.R_GOAL).sum() == term_e.sum()
    assert not term_i.any() and (done_i == done_e).all() and done_e.any()
    assert (r_i > 0).all() and (v_i_next[done_i] != 0).all()   # bootstrapped at every end
    epoch = torch.cat(seen[:len(seen) // cfg.epochs]).sort().values
    np.testing.assert_allclose(epoch, np.sort((adv_e + adv_i).ravel()), rtol=1e-5, atol=1e-7)
    ckpt = torch.load(os.path.join(out, "model.pt"), weights_only=True)
    assert ckpt["agent"]["critic.4.weight"].shape[0] == 2 and ckpt["config"]["value_heads"] == 2
    calls.clear()   # PPO has one reward, so one head and one GAE, whatever value_heads says
    ppo = agv.run(dataclasses.replace(cfg, algo="ppo", out=str(tmp_path / "ppo")), quiet=True)
    assert len(calls) == 1
    ckpt = torch.load(os.path.join(ppo, "model.pt"), weights_only=True)
    assert ckpt["agent"]["critic.4.weight"].shape[0] == 1


@pytest.mark.parametrize("heads", [1, 2])
def test_gamma_i_discounts_r_i_and_gamma_r_e(heads, tmp_path, monkeypatch):
    """gamma_i is r_i's discount: line 13 sums r_i's return with it, and with two value heads
    r_i's GAE runs on it while r_e's runs on gamma (the RND paper's 0.99 and 0.999). One
    critic has one discount for the sum: gamma."""
    gammas, normalisers = [], []
    real_gae, real_norm = agv.gae, agv.RewardNormaliser
    monkeypatch.setattr(agv, "gae", lambda *a: gammas.append(a[5]) or real_gae(*a))
    monkeypatch.setattr(agv, "RewardNormaliser", lambda n, gamma, *a: normalisers.append(gamma)
                        or real_norm(n, gamma, *a))
    cfg = tiny_config(tmp_path, value_heads=heads, gamma=0.999, gamma_i=0.9,
                      total_timesteps=64 + 128)
    agv.run(cfg, quiet=True)
    assert normalisers == [0.999, 0.9]   # r_e's (used with --norm-r-e), then r_i's
    assert gammas == ([0.999] if heads == 1 else [0.999, 0.9])


def test_lines_11_and_19_are_torch_s_adam_and_line_19_clips_the_gradient_norm(monkeypatch):
    made, clips = [], []
    real_adam, real_clip = torch.optim.Adam, torch.nn.utils.clip_grad_norm_

    def adam(params, **kw):
        made.append(kw)
        return real_adam(params, **kw)

    def clip(params, max_norm, **kw):
        clips.append(max_norm)
        return real_clip(params, max_norm, **kw)
    monkeypatch.setattr(torch.optim, "Adam", adam)
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", clip)
    cfg = agv.Config(lr=2e-4, rnd_lr=7e-4, max_grad_norm=0.3, num_envs=4, num_steps=32,
                     batch_size=64, warmup_steps=0, total_timesteps=128)
    next(agv.train(cfg))
    assert [kw["lr"] for kw in made] == [2e-4, 7e-4] and made[0]["eps"] == 1e-5
    assert clips == [0.3] * 6   # E = 3 epochs x 2 minibatches; the predictor is not clipped


def test_bounds_loss_is_zero_inside_the_action_box_and_pulls_the_mean_back():
    mu = torch.tensor([[0.5, -1.0], [1.5, -3.0]], requires_grad=True)
    loss = agv.bounds_loss(mu)
    assert loss.item() == pytest.approx((0 + 0 + 0.5 ** 2 + 2.0 ** 2) / 2)
    loss.backward()
    np.testing.assert_allclose(mu.grad, [[0, 0], [0.5, -2.0]])   # descent moves it inwards


def test_std_max_caps_the_policy_noise_and_the_entropy_bonus_cannot_pass_it():
    s = torch.randn(8, agv.OBS_DIM)
    free, capped = agv.ActorCritic(hidden=16), agv.ActorCritic(hidden=16, std_max=1.0)
    for agent in (free, capped):
        with torch.no_grad():
            agent.log_std.copy_(torch.tensor([-0.5, 0.5]))   # std 0.61 and 1.65
        agent.pi(s).entropy().sum(-1).mean().backward()
    np.testing.assert_allclose(free.std().detach(), np.exp([-0.5, 0.5]), rtol=1e-6)
    np.testing.assert_allclose(capped.std().detach(), [np.exp(-0.5), 1.0], rtol=1e-6)
    np.testing.assert_allclose(free.log_std.grad, [1.0, 1.0])   # d entropy / d log_std
    np.testing.assert_allclose(capped.log_std.grad, [1.0, 0.0])  # nothing pushes past the cap


def test_the_bounds_loss_brings_the_policy_mean_back_into_the_action_box_under_noise(
        tmp_path, monkeypatch):
    # The failure mode behind bound_coef: before any reward, advantages are noise, and a mean
    # that noise has walked out of [-1, 1] drives the same clipped force whatever is sampled,
    # so the policy gradient cannot bring it back. Start it at |mu| = 2.5 and train on pure
    # noise advantages (a high learning rate makes 20 iterations enough).
    monkeypatch.setattr(agv, "gae", lambda r, v, *rest: (lambda adv: (adv, v + adv))(
        np.random.default_rng(0).normal(0, 1e-3, r.shape)))
    make = agv.make_networks

    def mean_outside(cfg, device="cpu"):
        agent, rnd = make(cfg, device)
        with torch.no_grad():
            agent.actor[-1].bias.copy_(torch.tensor([2.5, -2.5]))
        return agent, rnd
    monkeypatch.setattr(agv, "make_networks", mean_outside)
    late = {}
    for bound_coef in (agv.Config.bound_coef, 0.0):
        cfg = tiny_config(tmp_path / str(bound_coef), algo="ppo", lr=0.01, bound_coef=bound_coef,
                          batch_size=64, total_timesteps=64 + 20 * 128)
        rows = agv.read_metrics(os.path.join(agv.run(cfg, quiet=True), "metrics.csv"))
        late[bound_coef] = [r["mu_abs"] for r in rows[-10:]]
    assert agv.Config.bound_coef > 0 and max(late[agv.Config.bound_coef]) < 1.5
    assert min(late[0.0]) > 2.0   # without it, the mean stays out


def test_each_algorithm_gets_its_own_std_cap_unless_one_is_given():
    # the sweep's choice (README): RND-PPO drives best with std <= 1, PPO explores best uncapped
    for algo, cap in (("rnd_ppo", 1.0), ("ppo", math.inf)):
        agent, _ = agv.make_networks(agv.Config(algo=algo))
        assert agent.log_std_max == (math.log(cap) if cap < math.inf else cap)
        for given, log_cap in ((0.0, math.inf), (2.0, math.log(2.0))):
            agent, _ = agv.make_networks(agv.Config(algo=algo, std_max=given))
            assert agent.log_std_max == log_cap
    with pytest.raises(ValueError, match="std_max must be at least 0"):
        agv.validate(agv.Config(std_max=-0.5))


@pytest.mark.parametrize("adv_norm", ["off", "minibatch", "ml-agents"])
def test_advantages_reach_eq6_raw_per_minibatch_or_averaged_and_normalised_over_t_m(
        adv_norm, tmp_path, monkeypatch):
    seen, made = [], []
    real_gae, real_loss = agv.gae, agv.ppo_loss
    monkeypatch.setattr(agv, "gae", lambda *a: made.append(real_gae(*a)) or made[-1])
    monkeypatch.setattr(agv, "ppo_loss", lambda lp, old, adv, eps: seen.append(adv.clone())
                        or real_loss(lp, old, adv, eps))
    cfg = tiny_config(tmp_path, adv_norm=adv_norm, total_timesteps=64 + 128)
    agv.run(cfg, quiet=True)
    per_epoch = len(seen) // cfg.epochs
    epoch = torch.cat(seen[:per_epoch]).sort().values   # each epoch passes every one once
    adv = sum(advantages for advantages, _ in made)     # GAE's, r_e's plus r_i's
    if adv_norm == "minibatch":
        for minibatch in seen:
            assert abs(minibatch.mean().item()) < 1e-5
            assert minibatch.std().item() == pytest.approx(1, 1e-4)
    elif adv_norm == "ml-agents":   # the two heads' mean, normalised once over all of T_m
        mean = adv / 2
        by_hand = (mean - mean.mean()) / (mean.std() + 1e-10)
        np.testing.assert_allclose(epoch, np.sort(by_hand.ravel()), rtol=1e-5, atol=1e-6)
        assert seen[0].std().item() != pytest.approx(1, abs=1e-3)   # not per minibatch
    else:   # as GAE gives them
        np.testing.assert_allclose(epoch, np.sort(adv.ravel()), rtol=1e-5, atol=1e-7)


def test_a_late_goal_reward_is_blown_up_by_line_14_s_normaliser_so_r_e_stays_raw():
    # The failure mode behind norm_r_e = False: 200 iterations of nothing but the step penalty,
    # then the first touch. Divided by the running std of a discounted return that has hardly
    # varied, the +5 arrives 87 times larger than it is, 10,000 times the step penalty.
    norm = agv.RewardNormaliser(16, gamma=0.99)
    penalty = np.full((64, 16), -1 / 2000)
    for _ in range(200):
        norm.update(penalty)
    late = penalty.copy()
    late[-1, 0] = agv.R_GOAL
    norm.update(late)
    assert norm.normalise(late)[-1, 0] > 80 * agv.R_GOAL
    assert not agv.Config.norm_r_e   # so by default line 15 gets r_e as Eq. (2) gives it (next)


def test_line_4_counts_m_to_m_from_the_budget_and_a_resume_goes_on_past_the_m_it_has_done(
        tmp_path):
    cfg = tiny_config(tmp_path, total_timesteps=64 + 3 * 128 - 5)   # 3 iterations, the last short
    records = list(agv.train(cfg))
    assert [(r["m"], r["M"]) for r in records] == [(1, 3), (2, 3), (3, 3)]
    assert records[-1]["global_step"] == 64 + 3 * 128   # M x T_m after the warm-up's 64
    out = agv.run(dataclasses.replace(cfg, total_timesteps=64 + 2 * 128), quiet=True)
    start = agv.load_checkpoint(os.path.join(out, "model.pt"), fit=True)
    longer = dataclasses.replace(cfg, total_timesteps=64 + 5 * 128)
    assert [(r["m"], r["M"]) for r in agv.train(longer, start)] == [(3, 5), (4, 5), (5, 5)]


def test_random_decisions_warm_up_the_observation_statistics_and_count_as_steps(tmp_path):
    cfg = tiny_config(tmp_path, warmup_steps=100)   # 100 over 4 envs: 25 random decisions each
    record = next(agv.train(cfg))
    t_m = cfg.num_envs * cfg.num_steps
    assert record["global_step"] == 100 + t_m
    assert record["state"]["obs_norm"].count == pytest.approx(1e-4 + 100 + t_m)   # line 6 too


def test_lines_7_to_12_take_r_i_on_s_t_plus_1_then_n_pre_predictor_steps(tmp_path):
    record = next(agv.train(tiny_config(tmp_path, n_pre=0)))   # f_hat as r_i saw it
    state = record["state"]
    with torch.no_grad():
        on_next = state["rnd"].r_i(torch.as_tensor(state["obs_norm"].normalise(record["s_next"])))
    # Eq. (3) on s_t+1; the paper's arm has no count
    np.testing.assert_allclose(record["r_i"], on_next.numpy(), rtol=1e-5)
    assert record["r_i_counted"] is None and record["episodic_factor"] is None
    for n_pre in (1, 3):
        record = next(agv.train(tiny_config(tmp_path, n_pre=n_pre)))
        adam = record["state"]["rnd_opt"]   # its step count, on any of its parameters
        steps = adam.state[adam.param_groups[0]["params"][0]]["step"].item()
        assert steps == len(record["rnd_losses"]) == n_pre


def test_line_15_weighs_r_e_hat_by_alpha_and_r_i_hat_by_beta_and_line_16_uses_it(tmp_path):
    cfg = tiny_config(tmp_path, value_heads=1, alpha=0.5, beta=3.0, norm_r_e=True)
    record = next(agv.train(cfg))
    np.testing.assert_allclose(record["r"], 0.5 * record["r_e_hat"] + 3.0 * record["r_i_hat"])
    v, v_next = record["v"][..., 0], record["v_next"][..., 0]
    adv, _ = agv.gae(record["r"], v, v_next, record["terminated"], record["done"], cfg.gamma,
                     cfg.gae_lambda)   # one critic: line 16 on line 15's r
    np.testing.assert_allclose(record["adv"], adv)


def test_line_15_with_two_value_heads_is_the_sum_of_the_two_parts_advantages(tmp_path):
    cfg = tiny_config(tmp_path, alpha=0.5, beta=3.0)   # two value heads: the default
    record = next(agv.train(cfg))
    assert record["r"] is None   # r itself is never formed: nothing would read it
    v, v_next, done = record["v"], record["v_next"], record["done"]
    adv_e, _ = agv.gae(0.5 * record["r_e_hat"], v[..., 0], v_next[..., 0], record["terminated"],
                       done, cfg.gamma, cfg.gae_lambda)
    adv_i, _ = agv.gae(3.0 * record["r_i_hat"], v[..., 1], v_next[..., 1], np.zeros_like(done),
                       done, cfg.gamma_i, cfg.gae_lambda)   # r_i's never terminates
    np.testing.assert_allclose(record["adv"], adv_e + adv_i)


def test_the_arms_are_the_paper_s_rnd_ppo_the_count_beyond_it_and_ppo_with_its_own_settings():
    paper, count, ppo = (agv.Config(algo=a) for a in ("rnd_ppo", "rnd_ppo_count", "ppo"))
    assert agv.Config().algo == "rnd_ppo" and paper.episodic_cell == 0.0   # the paper's r_i
    assert count.episodic_cell == 2.0 and ppo.episodic_cell == 0.0
    assert (paper.gamma, paper.std_max) == (count.gamma, count.std_max) == (0.999, 1.0)
    assert (ppo.gamma, ppo.std_max) == (0.999, 0.0) and agv.value_heads(ppo) == 1   # round 12
    assert agv.value_heads(paper) == agv.value_heads(count) == 2
    for a, b in ((paper, count), (count, ppo), (ppo, paper)):   # the study switches arms so
        assert agv.for_algo(a, b.algo) == b
    assert "beyond the paper" in agv.ALGO_LABELS["rnd_ppo_count"]
    with pytest.raises(ValueError, match="rnd_ppo_count is RND-PPO with the episodic count"):
        agv.validate(agv.Config(algo="rnd_ppo_count", episodic_cell=0.0))
    help_text = agv.build_parser().format_help()
    assert "rnd_ppo_count: RND-PPO with r_i divided by an episodic count (beyond the paper)" in \
        " ".join(help_text.split())


def test_a_decision_covers_top_speed_x_period_x_physics_dt_at_steady_full_force():
    empty = dataclasses.replace(agv.SCENES["complex_static"], name="empty", shelves=(),
                                start=(-15.0, 0.0))   # 8 m of full force along +x fit
    for period in (1, 2, 5):
        arena = agv.AGVArena(empty, 1, seed=0, decision_period=period)
        arena.reset()
        x = []
        for _ in range(100 // period):   # 2 s: the speed is steady (damping's time: 0.4 s)
            arena.step(np.array([[1.0, 0.0]]))
            x.append(arena._state()[0, 0])
        step = x[-1] - x[-2]   # the last decision's distance, at top speed
        assert step == pytest.approx(agv.TOP_SPEED * period * agv.PHYSICS_DT, rel=0.01), period
    assert agv.Config().decision_period == agv.DECISION_PERIOD == 5


def test_a_run_from_before_the_arms_resumes_and_evaluates_with_its_count(tmp_path,
                                                                         monkeypatch):
    """A run of --algo rnd_ppo from before the arms had the count on (its config says
    episodic_cell 2) and no decision_period: it resumes and evaluates as what it was."""
    out = agv.run(tiny_config(tmp_path, algo="rnd_ppo", episodic_cell=2.0,
                              total_timesteps=64 + 128), quiet=True)
    written_before(out, "decision_period")
    cfg = agv.load_policy(os.path.join(out, "model.pt"))[0]
    assert (cfg.algo, cfg.episodic_cell, cfg.decision_period) == ("rnd_ppo", 2.0, 5)
    counts, real = [], agv.EpisodicCount
    monkeypatch.setattr(agv, "EpisodicCount", lambda *a: counts.append(a) or real(*a))
    assert agv.main(["--resume", os.path.join(out, "model.pt"), "--total-timesteps",
                     str(64 + 2 * 128), "--quiet"]) == 0
    assert [c[2] for c in counts] == [2.0]   # trained on with its count of 2 m cells
    assert agv.main(["--eval", os.path.join(out, "model.pt"), "--episodes", "1"]) == 0


def test_r_e_reaches_line_15_raw_unless_norm_r_e(tmp_path):
    for norm in (False, True):
        out = agv.run(tiny_config(tmp_path / str(norm), norm_r_e=norm), quiet=True)
        rows = agv.read_metrics(os.path.join(out, "metrics.csv"))
        if norm:
            assert all(r["r_e_scale"] != 1 for r in rows)
        else:   # Eq. (2)'s own values: -1/MaxStep, or +5 on a touch
            assert all(r["r_e_scale"] == 1 and r["r_e_hat_max"] in (5.0, 1 / 2000) for r in rows)


def test_metrics_diagnose_the_policy_and_the_reward_scales(tmp_path):
    out = agv.run(tiny_config(tmp_path), quiet=True)
    rows = agv.read_metrics(os.path.join(out, "metrics.csv"))
    ckpt = torch.load(os.path.join(out, "model.pt"), weights_only=True)
    first, last = rows[0], rows[-1]
    # The untrained policy: mean near 0 (last layer gain 0.01), std 1, so a sampled action value
    # falls outside [-1, 1] with probability 2 P(z > 1) = 0.317 (256 samples per iteration).
    assert first["mu_abs"] < 0.05 and first["std"] == pytest.approx(1.0, abs=1e-2)
    assert abs(first["clip_frac"] - 0.317) < 0.12
    for name in ("r_e", "r_i"):   # each scale is what that normaliser divides by, at the end
        if name == "r_e" and not agv.Config.norm_r_e:
            continue                                       # not rescaled: the next test
        var = ckpt[f"{name}_norm"]["rms"]["var"].item()
        assert last[f"{name}_scale"] == pytest.approx(math.sqrt(var + 1e-8), rel=1e-5)
        assert last[f"{name}_hat_max"] > 0
    assert all(math.isfinite(r["explained_var"]) for r in rows)
    ret = np.array([1.0, 2.0, 4.0])   # the critic's score: 1 perfect, 0 the mean, < 0 worse
    assert agv.explained_variance(ret, ret) == 1.0
    assert agv.explained_variance(ret, np.full(3, ret.mean())) == pytest.approx(0.0)
    assert agv.explained_variance(ret, ret[::-1]) < 0
    ppo = agv.read_metrics(os.path.join(agv.run(tiny_config(tmp_path / "ppo", algo="ppo"),
                                                  quiet=True), "metrics.csv"))
    assert all(math.isnan(r["r_i_scale"]) and r["r_i_hat_max"] == 0 for r in ppo)


def test_metrics_and_the_progress_line_average_the_last_100_finished_episodes(tmp_path,
                                                                             monkeypatch):
    short = agv.Scene("short", 10.0, (-2.5, -2.5), ((2.5, 2.5),), (), 8, 10.0)   # 8 decisions
    monkeypatch.setitem(agv.SCENES, "short", short)
    seen, rows, real = [], [], agv.train

    def keep_episodes(*args):   # every finished episode, in order
        for record in real(*args):
            seen.extend(record["episodes"])
            yield record
    monkeypatch.setattr(agv, "train", keep_episodes)
    real_log = agv.RunFiles.log
    monkeypatch.setattr(agv.RunFiles, "log", lambda self, record: (
        real_log(self, record), rows.append((len(seen), self.rows[-1]))))
    agv.run(tiny_config(tmp_path, scene="short", total_timesteps=64 + 12 * 128), quiet=True)
    assert rows[-1][0] > 150   # more episodes than the window
    for n, row in rows:
        last = seen[max(0, n - 100):n]
        assert row["episodes"] == len(last) == min(n, 100)
        assert row["return_mean"] == pytest.approx(np.mean([e[0] for e in last]))
        assert row["success_rate"] == pytest.approx(np.mean([e[2] for e in last]))
    assert "last 100 episodes: return" in agv.progress_line(rows[-1][1], 10_000)
    assert "last   3 episodes" in agv.progress_line(rows[-1][1] | dict(episodes=3), 10_000)


def test_a_dynamic_scene_s_metrics_give_each_target_spot_s_success(tmp_path, monkeypatch):
    two = agv.Scene("two", 10.0, (0.0, 0.0), ((1.2, 0.0), (-4.0, 4.0)), (), 12, 10.0)
    monkeypatch.setitem(agv.SCENES, "two", two)   # one spot a push away, one far
    seen, real = [], agv.train

    def keep_episodes(*args):
        for record in real(*args):
            seen.extend(record["episodes"])
            yield record
    monkeypatch.setattr(agv, "train", keep_episodes)
    agv.run(tiny_config(tmp_path, scene="two", total_timesteps=64 + 6 * 128), quiet=True)
    row = agv.read_metrics(tmp_path / "metrics.csv")[-1]
    last = seen[-100:]
    for k in (0, 1):   # the success rate of the episodes whose target was spot k
        reached = [e[2] for e in last if e[3] == k]
        assert reached and row[f"success_spot{k}"] == pytest.approx(np.mean(reached))
    assert row["success_spot0"] > row["success_spot1"]
    spots = np.array(two.targets)   # the spot an episode names is the one it was driving to
    arena = agv.AGVArena(two, 8, seed=3)
    arena.reset()
    for _ in range(two.max_steps):   # standing still: every episode truncated at once
        obs, _, _, _, info = arena.step(np.zeros((8, 2)))
    done = info["_episode"]
    assert done.all() and np.allclose(spots[info["episode"]["spot"]], info["final_obs"][:, [3, 5]])
    assert "success_spot0" not in agv.read_metrics(agv.run(
        tiny_config(tmp_path / "static"), quiet=True) + "/metrics.csv")[-1]


def test_rnd_target_scale_weights_only_the_target_s_coordinates_in_rnd_s_input():
    s = torch.randn(4, agv.OBS_DIM)
    for inputs, target_cols in (("all", [3, 5]), ("position", [2, 3])):
        plain, scaled = agv.RND(8, 4, inputs), agv.RND(8, 4, inputs, target_scale=5.0)
        ratio = scaled.seen(s) / plain.seen(s)
        expected = torch.ones(ratio.shape[1])
        expected[target_cols] = 5.0
        torch.testing.assert_close(ratio, expected.expand_as(ratio))
    cfg = agv.Config(rnd_target_scale=5.0, rnd_hidden=8, rnd_k=4)
    assert agv.make_networks(cfg)[1].seen(s)[0, 3] == 5 * s[0, 3]   # the setting reaches RND


def test_episodic_count_divides_r_i_by_the_root_of_this_episode_s_visits_to_its_cell():
    count = agv.EpisodicCount(num_envs=2, side=4.0, cell=2.0)   # 2 x 2 cells of 2 m
    pos = np.array([[[-1.5, -1.5], [0.5, 0.5]],    # t=0: env 0 in cell (0, 0), env 1 in (1, 1)
                    [[-0.5, -0.5], [1.5, 1.9]],    # t=1: both in the same cells again
                    [[-1.0, -1.0], [-1.5, 1.5]],   # t=2: env 0 again, and its episode ends;
                    [[-1.0, -1.0], [0.6, 0.6]]])   # env 1 in (0, 1), then back in (1, 1)
    done = np.zeros((4, 2), bool)
    done[2, 0] = done[3, 1] = True                 # env 1's episode ends on the last row
    np.testing.assert_allclose(count.factor(pos, done), [[1, 1], [2 ** -0.5, 2 ** -0.5],
                                                         [3 ** -0.5, 1], [1, 3 ** -0.5]])
    # the next iteration: env 0's episode goes on, env 1's is new
    np.testing.assert_allclose(count.factor(pos[:1], done[:1]), [[2 ** -0.5, 1]])
    edge = agv.EpisodicCount(1, 5.0, 2.0)   # 3 x 3 cells, the last 1 m wide
    wall = np.array([[[2.5, 2.5]], [[2.4, -2.5]], [[2.5, 2.4]]])   # on the walls' faces
    np.testing.assert_allclose(edge.factor(wall, np.zeros((3, 1), bool)).ravel(),
                               [1, 1, 2 ** -0.5])
    assert edge.visits.shape == (1, 9) and edge.visits[0, 8] == 2 and edge.visits[0, 6] == 1


def test_episodic_cell_multiplies_r_i_by_that_factor_before_line_13_and_is_off_at_0(tmp_path):
    plain = agv.train(tiny_config(tmp_path, episodic_cell=0.0))
    damped = agv.train(tiny_config(tmp_path, episodic_cell=2.0))
    assert agv.Config(algo="rnd_ppo_count").episodic_cell == 2.0   # the count arm's default
    p1, d1 = next(plain), next(damped)
    np.testing.assert_array_equal(d1["s_next"], p1["s_next"])   # the same first T_m
    assert p1["episodic_factor"] is None and p1["r_i_counted"] is None
    count = agv.EpisodicCount(TINY["num_envs"], agv.SCENES["simple_static"].side, 2.0)
    factor = count.factor(p1["s_next"][..., [0, 2]], p1["done"])
    np.testing.assert_array_equal(d1["episodic_factor"], factor)
    assert factor.min() < 0.5 and factor.max() == 1.0   # revisits damped, first visits not
    np.testing.assert_array_equal(d1["r_i"], p1["r_i"])   # Eq. (3)'s r_i keeps its name
    np.testing.assert_allclose(d1["r_i_counted"], p1["r_i"] * factor, rtol=1e-6)
    # line 13's statistics are those of the damped r_i
    line_13 = agv.RewardNormaliser(TINY["num_envs"], d1["state"]["r_i_norm"].gamma,
                                   agv.Config().r_i_window)
    line_13.update(d1["r_i_counted"])
    assert float(d1["state"]["r_i_norm"].scale) == pytest.approx(float(line_13.scale))
    np.testing.assert_allclose(d1["r_i_hat"], d1["r_i_counted"] / line_13.scale, rtol=1e-6)
    # the counts go on into the next iteration, as the episodes do
    d2 = next(damped)
    np.testing.assert_array_equal(d2["episodic_factor"], count.factor(
        d2["s_next"][..., [0, 2]], d2["done"]))
    with pytest.raises(ValueError, match="episodic_cell must be 0 .off. or at least 0.1 m"):
        agv.validate(agv.Config(episodic_cell=0.01))


def written_before(out, setting):
    """The run in `out` as a run written before `setting` existed: neither its model.pt nor
    its config.json holds it."""
    ckpt = torch.load(os.path.join(out, "model.pt"), weights_only=True)
    del ckpt["config"][setting]
    torch.save(ckpt, os.path.join(out, "model.pt"))
    with open(os.path.join(out, "config.json")) as f:
        saved = {k: v for k, v in json.load(f).items() if k != setting}
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump(saved, f)


def test_a_model_from_before_the_episodic_count_resumes_and_evaluates_without_it(tmp_path):
    cfg = tiny_config(tmp_path, episodic_cell=0.0, total_timesteps=64 + 128)
    out = agv.run(cfg, quiet=True)
    written_before(out, "episodic_cell")
    assert agv.load_policy(os.path.join(out, "model.pt"))[0].episodic_cell == 0.0
    assert agv.main(["--resume", os.path.join(out, "model.pt"), "--total-timesteps",
                     str(64 + 2 * 128), "--quiet"]) == 0
    with open(os.path.join(out, "config.json")) as f:
        assert json.load(f)["episodic_cell"] == 0.0


def test_target_obs_agent_gives_the_target_relative_to_the_agv_in_training_and_evaluation(
        tmp_path, monkeypatch):
    short = dataclasses.replace(agv.SCENES["simple_dynamic"], name="short", max_steps=7)
    world, agent = (agv.AGVArena(short, 6, seed=2, target_obs=k) for k in ("world", "agent"))
    (o_w, _), (o_a, _) = world.reset(), agent.reset()
    rng, ends = np.random.default_rng(0), 0
    for _ in range(30):   # the same drive in both, through restarts at new targets
        a, goal = rng.uniform(-1, 1, (6, 2)), agent.target_positions.copy()
        o_w, *_, info_w = world.step(a)
        o_a, *_, info_a = agent.step(a)
        end, last = info_a["_final_obs"], info_a["final_obs"]
        np.testing.assert_allclose(last[:, [3, 5]], goal - last[:, [0, 2]], atol=1e-5)
        np.testing.assert_allclose(info_w["final_obs"][:, [3, 5]], goal, atol=1e-6)
        ends += end.sum()
    assert ends >= 6 * 4   # every copy ended episodes, at targets drawn anew
    np.testing.assert_allclose(o_a[:, [3, 5]], agent.target_positions - agent.positions, atol=1e-5)
    assert np.array_equal(np.delete(o_a, [3, 5], 1), np.delete(o_w, [3, 5], 1))
    assert (o_a[:, 4] == agv.HEIGHT_Y).all()
    # the setting reaches the arena of train(), evaluate(), the novelty map and the GIF
    seen = []
    real_init = agv.AGVArena.__init__
    monkeypatch.setattr(agv.AGVArena, "__init__", lambda self, *a, **kw: (
        seen.append(kw.get("target_obs", "world")), real_init(self, *a, **kw))[1])
    out = agv.run(tiny_config(tmp_path, scene="simple_dynamic", target_obs="agent"), quiet=True)
    agv.evaluate(out + "/model.pt", episodes=2)
    agv.novelty(out + "/model.pt", grid=4)
    _, scene, recorded = agv.record_episodes(out + "/model.pt")
    assert seen == ["agent"] * 4
    spots = np.array(scene.targets)
    for frame in recorded[0]:   # every frame's target is a spot, the last one's too
        assert np.isclose(spots, frame["target"], atol=1e-4).all(1).any()
    with pytest.raises(ValueError, match="unknown target_obs 'ego'; valid: world, agent"):
        agv.validate(agv.Config(target_obs="ego"))


@slow
def test_short_training_beats_a_random_policy(tmp_path, monkeypatch):
    # A small open room: the target is 7 m away in a straight line, MaxStep 200.
    room = agv.Scene("room", 10.0, (-2.5, -2.5), ((2.5, 2.5),), (), 200, 10.0)
    monkeypatch.setitem(agv.SCENES, "room", room)
    arena, rng = agv.AGVArena(room, 32, seed=0), np.random.default_rng(0)
    arena.reset()
    random_returns = []
    while len(random_returns) < 64:
        *_, info = arena.step(rng.uniform(-1, 1, (32, 2)))
        random_returns += list(info["episode"]["r"][info["_episode"]])
    cfg = agv.Config(scene="room", num_envs=16, total_timesteps=80_000, out=str(tmp_path))
    out = agv.run(cfg, quiet=True)
    rows = agv.read_metrics(os.path.join(out, "metrics.csv"))
    assert rows[-1]["return_mean"] > np.mean(random_returns) + 1.0
    result = agv.evaluate(os.path.join(out, "model.pt"), episodes=16)
    assert result["success_rate"] >= 0.9


def test_a_nan_loss_stops_training_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = agv.ppo_loss

    def poisoned(*args):
        calls["n"] += 1
        loss = real(*args)
        return loss * float("nan") if calls["n"] > 6 else loss   # 6 = one iteration's steps

    monkeypatch.setattr(agv, "ppo_loss", poisoned)
    with pytest.raises(FloatingPointError, match="policy loss is nan at step 192;"):
        agv.run(tiny_config(tmp_path, total_timesteps=10_000), quiet=True)   # its first step
    ckpt = torch.load(tmp_path / "model.pt", weights_only=True)
    assert ckpt["global_step"] == 64 + 128
    assert all(torch.isfinite(p).all() for p in ckpt["agent"].values())


def test_a_nan_in_the_first_iteration_is_named_by_its_first_step_not_0(tmp_path, monkeypatch):
    monkeypatch.setattr(agv, "ppo_loss", lambda *a: torch.tensor(float("nan"), requires_grad=True))
    with pytest.raises(FloatingPointError, match="policy loss is nan at step 64;"):
        agv.run(tiny_config(tmp_path), quiet=True)   # after the 64 warm-up steps


def test_a_nan_mid_iteration_saves_the_finished_iteration_not_the_half_updated_weights(
        tmp_path, monkeypatch):
    # The copy of the last finished iteration must not share tensors with the live networks
    # and optimisers: the NaN comes at iteration 2's second minibatch, after one Adam step of it.
    finished = tmp_path / "one_iteration"
    agv.run(tiny_config(finished, total_timesteps=64 + 128), quiet=True)
    calls, real = {"n": 0}, agv.ppo_loss

    def poisoned(*args):
        calls["n"] += 1
        return real(*args) * (float("nan") if calls["n"] == 8 else 1.0)   # 6 per iteration
    monkeypatch.setattr(agv, "ppo_loss", poisoned)
    with pytest.raises(FloatingPointError, match="policy loss is nan"):
        agv.run(tiny_config(tmp_path / "nan", total_timesteps=10_000), quiet=True)
    saved, reference = (torch.load(d / "model.pt", weights_only=True)
                        for d in (tmp_path / "nan", finished))
    assert saved["global_step"] == reference["global_step"] == 64 + 128
    for part in ("agent", "rnd"):
        for name, x in reference[part].items():
            assert torch.equal(saved[part][name], x), (part, name)
    for part in ("opt", "rnd_opt"):
        for k, moments in reference[part]["state"].items():
            for key, x in moments.items():   # step, exp_avg, exp_avg_sq
                assert torch.equal(saved[part]["state"][k][key], x), (part, k, key)


def test_atomic_write_keeps_the_previous_file_on_a_crash(tmp_path):
    path = tmp_path / "f.bin"
    agv.write_atomic(path, lambda f: f.write(b"complete"))

    def crash(f):
        f.write(b"half")
        raise RuntimeError("crash mid-write")
    with pytest.raises(RuntimeError):
        agv.write_atomic(path, crash)
    assert path.read_bytes() == b"complete"


def test_metrics_are_appended_and_model_pt_is_written_every_k_iterations(tmp_path, monkeypatch):
    monkeypatch.setattr(agv, "CHECKPOINT_EVERY", 3)
    writes, texts, real_write, real_log = [], [], agv.write_atomic, agv.RunFiles.log
    monkeypatch.setattr(agv, "write_atomic", lambda path, w: (writes.append(
        os.path.basename(path)), real_write(path, w)))

    def log_and_read(self, *args):
        real_log(self, *args)
        texts.append(open(self.metrics).read())
    monkeypatch.setattr(agv.RunFiles, "log", log_and_read)
    agv.run(tiny_config(tmp_path, total_timesteps=64 + 8 * 128), quiet=True)
    assert len(texts) == 8 and all(b.startswith(a) for a, b in zip(texts, texts[1:]))
    assert [len(x.splitlines()) for x in texts] == list(range(2, 10))   # header + one per row
    assert writes.count("metrics.csv") == 1           # the header; rows are appended
    assert writes.count("model.pt") == 3              # iterations 3 and 6, and the end (8)
    assert [writes.count(f"model_{p}pct.pt") for p in agv.SNAPSHOTS] == [1, 1, 1]


def test_a_crash_between_checkpoints_loses_no_row_on_resume(tmp_path, monkeypatch):
    monkeypatch.setattr(agv, "CHECKPOINT_EVERY", 3)
    real_log, real_exit = agv.RunFiles.log, agv.RunFiles.__exit__

    def log_then_die(self, record):   # like kill -9 after iteration 5: nothing saved
        real_log(self, record)
        if len(self.rows) == 5:
            raise RuntimeError("killed")
    monkeypatch.setattr(agv.RunFiles, "log", log_then_die)
    monkeypatch.setattr(agv.RunFiles, "__exit__", lambda self, *exc: False)
    cfg = tiny_config(tmp_path, total_timesteps=64 + 8 * 128)
    with pytest.raises(RuntimeError):
        agv.run(cfg, quiet=True)
    before = (tmp_path / "metrics.csv").read_text().splitlines()
    assert len(before) == 1 + 5
    assert torch.load(tmp_path / "model.pt", weights_only=True)["global_step"] == 64 + 3 * 128
    with open(tmp_path / "metrics.csv", "a") as f:
        f.write("1234,5.")                           # a row cut short mid-write
    monkeypatch.setattr(agv.RunFiles, "log", real_log)
    monkeypatch.setattr(agv.RunFiles, "__exit__", real_exit)
    agv.run(cfg, resume=str(tmp_path / "model.pt"), quiet=True)
    after = agv.read_metrics(tmp_path / "metrics.csv")
    assert [r["global_step"] for r in after] == [64 + k * 128 for k in range(1, 9)]
    assert (tmp_path / "metrics.csv").read_text().splitlines()[:4] == before[:4]   # kept as
    # written up to the checkpoint; the rows after it were trained again


@slow
def test_ctrl_c_saves_everything_and_exits_130_saying_how_to_continue(tmp_path):
    proc = subprocess.Popen([sys.executable, "rnd_ppo_agv.py", "--out", str(tmp_path),
                             "--total-timesteps", "10000000", "--num-envs", "4",
                             "--num-steps", "32", "--batch-size", "64"],
                            cwd=os.path.dirname(os.path.abspath(agv.__file__)),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 60
    while not (tmp_path / "model.pt").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    output, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, output   # so that `train && eval` stops here
    assert f"continue with: python rnd_ppo_agv.py --resume {tmp_path / 'model.pt'}" in output
    for name in ("model.pt", "metrics.csv", "curves.png", "config.json"):
        assert (tmp_path / name).exists(), name
    ckpt = torch.load(tmp_path / "model.pt", weights_only=True)
    rows = agv.read_metrics(tmp_path / "metrics.csv")
    assert rows[-1]["global_step"] == ckpt["global_step"] > 64


@pytest.mark.parametrize("argv, message", [
    (["--scene", "warehouse"], "valid scenes: simple_static"),
    (["--algo", "sac"], "valid: ppo, rnd_ppo, rnd_ppo_count"),
    (["--total-timesteps", "-5"], "total_timesteps must be at least 1"),
    (["--batch-size", "4096", "--num-envs", "4", "--num-steps", "64"], "larger than the rollout"),
    (["--gamma", "1.5"], "gamma must lie in [0, 1]"),
    (["--gamma-i", "-0.1"], "gamma_i must lie in [0, 1]"),
    (["--device", "tpu"], "valid: auto, cpu, cuda"),
    (["--rnd-input", "rays"], "valid: all, position"),
    (["--value-heads", "3"], "unknown value_heads 3; valid: 1, 2"),
    (["--seed", "-1"], "seed must lie in [0, 2^63-1]"),
    (["--seed", str(2 ** 64)], "seed must lie in [0, 2^63-1]"),
    (["--beta", "inf"], "beta must be a finite number"),
    (["--std-max", "1e-400"], "too small for a float"),
    (["--episodic-cell", "-1"], "episodic_cell must be at least 0"),
    (["--adv-norm", "--batch-size", "1"], "a minibatch of one has not: batch_size 1"),
    (["--adv-norm", "--batch-size", "3"], "batch_size 3 cuts T_m's 1,024 decisions into such"),
    (["--num-envs", "4", "--num-steps", "64", "--batch-size", "255", "--adv-norm"],
     "batch_size 255 cuts T_m's 256 decisions"),
    (["--adv-norm", "median"], "unknown adv_norm 'median'; valid: off, minibatch, ml-agents"),
    (["--total-timesteps", "1000"], "leaves no training after the 2,048 warm-up steps"),
])
def test_cli_refuses_bad_settings_before_training(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        agv.main(argv + ["--out", str(tmp_path / "run")])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_cli_actions_exclude_each_other(capsys):
    with pytest.raises(SystemExit) as e:
        agv.main(["--eval", "a/model.pt", "--compare"])
    assert e.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def test_flags_take_the_type_of_their_default():
    args = agv.build_parser().parse_args(["--seed", "3", "--beta", "2", "--scene", "x"])
    assert (args.seed, args.beta, args.scene) == (3, 2.0, "x")
    assert type(args.seed) is int and type(args.beta) is float
    assert "total_timesteps" not in args        # not given: --resume keeps the saved value

    @dataclasses.dataclass
    class WithSwitch:
        render: bool = dataclasses.field(default=False, metadata={"help": "draw", "group": "g"})
    (field,) = dataclasses.fields(WithSwitch)
    assert agv.flag_options(field)["action"] is agv.argparse.BooleanOptionalAction


@draws_curves
def test_curves_start_at_20_episodes_with_the_4_8_line_labelled_and_lengths_from_0(tmp_path,
                                                                                  monkeypatch):
    figures, real = [], agv.save_figure
    monkeypatch.setattr(agv, "save_figure", lambda fig, *a, **k: (figures.append(fig),
                                                                  real(fig, *a, **k)))
    rows = [dict(global_step=k * 1000, episodes=min(5 * k, 100), return_mean=-1 + k / 10,
                 ep_len_mean=900.0 - k) for k in range(1, 30)]   # 20 episodes from k = 4
    agv.plot_curves(rows, str(tmp_path / "c.png"), "a run")
    ax_r, ax_l = figures[0].axes[:2]
    for ax in (ax_r, ax_l):
        (line,) = [line for line in ax.get_lines()
                   if not line.get_label().startswith(f"return {agv.SOLVED_RETURN}")]
        y = line.get_ydata()
        assert np.isnan(y[:3]).all() and not np.isnan(y[3:]).any()
    assert ax_l.get_ylim()[0] == 0 and (tmp_path / "c.png").stat().st_size > 0
    labels = [text.get_text() for text in figures[0].legends[0].get_texts()]
    assert any(label.startswith(f"return {agv.SOLVED_RETURN}") for label in labels)


def test_eval_says_it_runs_the_deterministic_policy_on_one_thread(finished_run, capsys,
                                                                 monkeypatch):
    threads = []
    monkeypatch.setattr(agv.torch, "set_num_threads", lambda n: threads.append(n))
    assert agv.main(["--eval", str(finished_run / "model.pt"), "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert "the deterministic policy (the mean action): success rate" in out
    assert "over 2 episodes" in out and threads == [1]


def test_episode_gif_has_a_frame_per_stride_of_each_episode(tmp_path, monkeypatch):
    from PIL import Image
    room = agv.Scene("room", 10.0, (-2.5, -2.5), ((2.5, 2.5),), ((-1.0, 0.0, 1.0, 1.0),), 60, 10.0)
    monkeypatch.setitem(agv.SCENES, "room", room)   # short episodes: a quick GIF
    model = agv.run(tiny_config(tmp_path / "g", scene="room"), quiet=True) + "/model.pt"
    once = agv.record_episodes(str(model), episodes=2)
    monkeypatch.setattr(agv, "record_episodes", lambda *args: once)   # animate's, recorded once
    _, _, recorded = once
    lengths = [len(ep) for ep in recorded]               # steps + 1: the first obs and each next
    assert all(f["done"] == (t == len(ep) - 1) for ep in recorded for t, f in enumerate(ep))
    gif = tmp_path / "g" / "episode.gif"
    seconds, fps = 1.0, 5                                 # at most 5 frames an episode
    frames, reached = agv.animate(str(model), str(gif), episodes=2, seconds=seconds, fps=fps)
    expected = 0
    for n in lengths:   # and the last, with its banner, held for a second
        stride = math.ceil(n / (seconds * fps))
        expected += len(set(range(0, n, stride)) | {n - 1}) + fps
    assert frames == expected and Image.open(gif).n_frames > 1
    assert reached == [ep[-1]["reached"] for ep in recorded]
    assert Image.open(gif).size[0] >= 600
    assert gif.stat().st_size < 3e6
    assert all(f["r_i"] is not None and f["r_i"] >= 0 for ep in recorded for f in ep)


def test_one_record_per_iteration_holds_what_metrics_and_explain_print(tmp_path, monkeypatch):
    """The one hand-off between train() and the rest: a record per iteration. metrics.csv's
    row is computed from it, --explain prints from it, and its numbers are train()'s own."""
    records, real = [], agv.train

    def keep(*args):
        for record in real(*args):
            records.append(record)
            yield record
    monkeypatch.setattr(agv, "train", keep)
    cfg = tiny_config(tmp_path, total_timesteps=64 + 128)
    agv.run(cfg, quiet=True)
    (record,), (row,) = records, agv.read_metrics(tmp_path / "metrics.csv")
    T, N = cfg.num_steps, cfg.num_envs
    assert record["global_step"] == row["global_step"] == 64 + 128
    assert record["s_hat"].shape == record["s_next"].shape == (T, N, agv.OBS_DIM)
    assert record["adv"].shape == (T, N) and record["ret"].shape == (T, N, 2)
    for name, value in agv.metrics_of(record, cfg).items():   # the row is the record's
        assert row[name] == pytest.approx(float(f"{value:.6g}"), nan_ok=True), name
    kls = [((s["logp"] - s["logp_old"]).exp() - 1 - (s["logp"] - s["logp_old"])).mean().item()
           for s in record["updates"][-1]]   # k3 of joschu.net/blog/kl-approx.html, last epoch
    assert row["approx_kl"] == pytest.approx(np.mean(kls), rel=1e-5)
    # train()'s own numbers: line 15's parts and line 16's advantages, head by head
    r_i_hat = record["r_i"] / record["state"]["r_i_norm"].scale
    np.testing.assert_allclose(record["r_i_hat"], r_i_hat, rtol=1e-6)
    v, v_next, done = record["v"], record["v_next"], record["done"]
    adv_e, _ = agv.gae(record["r_e_hat"], v[..., 0], v_next[..., 0], record["terminated"], done,
                       cfg.gamma, cfg.gae_lambda)
    adv_i, _ = agv.gae(cfg.beta * r_i_hat, v[..., 1], v_next[..., 1], np.zeros_like(done), done,
                       cfg.gamma_i, cfg.gae_lambda)
    np.testing.assert_allclose(record["adv"], adv_e + adv_i, rtol=1e-5, atol=1e-6)
    assert [len(epoch) for epoch in record["updates"]] == [T * N // cfg.batch_size] * cfg.epochs
    text = "\n".join(line for _, _, lines in agv.explain_lines(record, cfg, cfg.total_timesteps)
                     for line in lines)   # what --explain prints
    assert agv.stats(record["r_i"]) in text and agv.stats(record["adv"]) in text
    assert f"policy loss {record['updates'][-1][-1]['policy_loss'].item():+.4f}" in text


@pytest.mark.parametrize("algo", ["rnd_ppo", "ppo"])
def test_explain_prints_each_pseudocode_line_in_order_and_writes_nothing(algo, tmp_path,
                                                                         monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv = ["--explain", "--algo", algo] + [f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]
    assert agv.main(argv) == 0
    out = capsys.readouterr().out
    heads = [line.split(":")[0] for line in out.splitlines() if line and not line[0].isspace()]
    assert heads[1:] == ["Lines 1-3", "warm-up", "Line 4", "Line 5", "Line 6", "Lines 7-12",
                         "Lines 13-14", "Line 15", "Line 16", "Lines 17-20"]
    assert [f"epoch {k}/3" in out for k in (1, 2, 3)] == [True] * 3
    assert ("after N_pre = 4 Adam steps" in out) == (algo == "rnd_ppo")
    assert os.listdir(tmp_path) == []                      # no runs/ folder, nothing


# =============================================================================================
# Run files: what happens when ... (the README's table; each test first did the harm it names)
# =============================================================================================

def files_of(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def one_error_line(capsys):
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A tiny finished run (model.pt, snapshots, metrics.csv) to copy, damage and resume."""
    out = tmp_path_factory.mktemp("finished")
    agv.run(tiny_config(out, total_timesteps=64 + 8 * 128), quiet=True)
    return out


def copy_run(src, dst):
    dst.mkdir(parents=True, exist_ok=True)
    for name, data in files_of(src).items():
        (dst / name).write_bytes(data)
    return dst


def test_a_signal_during_a_save_is_held_until_it_ends_and_a_finished_run_then_ends_as_usual(
        tmp_path, monkeypatch):
    flag = {"now": 0, "saving": True}
    with agv.deferred_signals(flag):
        os.kill(os.getpid(), signal.SIGTERM)   # no KeyboardInterrupt: the save goes on
        time.sleep(0.05)
        assert flag["now"] == signal.SIGTERM
    real, saves = agv.RunFiles.save, []

    def save_with_a_signal(self, path):   # a SIGTERM in the middle of the final save
        if self.stop["saving"]:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
        saves.append(path)
        real(self, path)
    monkeypatch.setattr(agv.RunFiles, "save", save_with_a_signal)
    out = agv.run(tiny_config(tmp_path), quiet=True)   # finished: no Interrupted
    saved = torch.load(os.path.join(out, "model.pt"), weights_only=True)
    assert saved["global_step"] == 64 + 3 * 128


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="reads /proc (Linux)")
def test_a_stop_signal_while_the_script_starts_ends_it_in_one_line_with_nothing_written(
        tmp_path):
    for signum in (signal.SIGINT, signal.SIGTERM):
        out = tmp_path / f"r{signum}"
        proc = subprocess.Popen([sys.executable, agv.__file__, "--out", str(out), "--quiet",
                                 *TINY_FLAGS], stderr=subprocess.PIPE, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        for _ in range(200):   # numpy loaded: the imports are under way, torch's still to come
            with open(f"/proc/{proc.pid}/maps") as maps:
                if "numpy" in maps.read():
                    break
            time.sleep(0.01)
        proc.send_signal(signum)
        err = proc.communicate(timeout=60)[1]
        assert proc.returncode == 128 + signum and "Traceback" not in err, err
        assert err.count("\n") == 1 and not out.exists()


def test_run_works_from_a_thread_that_is_not_the_main_one(tmp_path):
    errors = []

    def train():
        try:
            agv.run(tiny_config(tmp_path), quiet=True)
        except Exception as e:   # "signal only works in main thread", before
            errors.append(e)
    worker = threading.Thread(target=train)
    worker.start()
    worker.join(120)
    assert not errors and agv.read_metrics(tmp_path / "metrics.csv")[-1]["global_step"] == 448


def test_a_study_worker_whose_study_is_gone_takes_no_next_run(tmp_path):
    code = ("import sys, rnd_ppo_agv as agv; agv.STUDY_PARENT = -1; "
            "agv.study_job(agv.Config(out=sys.argv[1]), agv.SCENES['simple_static'])")
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path / "r")], cwd=os.path.dirname(
        agv.__file__), capture_output=True, timeout=60)
    assert done.returncode == 128 + signal.SIGTERM and not (tmp_path / "r").exists()


@pytest.mark.parametrize("argv, message", [
    (["--episodes", "3"], "--episodes means nothing when training"),
    (["--seeds", "3"], "--seeds means nothing when training"),
    (["--jobs", "1", "--eval", "m.pt"], "--jobs means nothing with --eval"),
    (["--eval", "m.pt", "--render", "--gif"], "--render means nothing with --eval (--render and"),
    (["--eval", "m.pt", "--num-envs", "4"], "--num-envs means nothing with --eval"),
    (["--resume", "m.pt", "--overwrite"], "--overwrite means nothing with --resume"),
    (["--plot-scenes", "--beta", "1"], "--beta means nothing with --plot-scenes"),
    (["--plot-scenes", "--decision-period", "0"], "decision_period must lie in [1, 100], got 0"),
])
def test_a_flag_that_does_nothing_in_the_chosen_action_is_refused(argv, message, tmp_path,
                                                                    monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        agv.main(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not list(tmp_path.iterdir())   # nothing drawn or trained


def test_compare_without_a_readme_prints_its_table_and_says_so(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    row = dict(scene="simple_static", algo="rnd_ppo", seeds=1, budget=1e6, paper=0.18e6,
               fell=0, final_return=4.9, final_len=60, success=1.0, random=0.2,
               solved=[(1e5, 1.0)], area=[4.0])
    monkeypatch.setattr(agv, "compare", lambda *a, **kw: [row, dict(row, algo="ppo")])
    assert agv.main(["--compare", "--scene", "all"]) == 0
    out = capsys.readouterr().out
    assert "| simple_static | rnd_ppo | 1/1" in out and "README.md not updated" in out
    assert (tmp_path / "figures" / "results.md").exists()


def test_a_run_s_own_files_are_its_names_and_their_temporary_copies_only():
    for name in ("config.json", "model.pt", "model_50pct.pt", "model_step1024.pt", "run.lock",
                 "episode.gif", "trajectories.png", "model.pt.4242.tmp", "episode.gif.7.tmp.gif"):
        assert agv.own_file(name), name
    for name in ("notes.tmp", "notes.txt", "model.pt.tmp", "config.json.x.tmp", "data"):
        assert not agv.own_file(name), name


def test_a_new_run_takes_only_a_missing_or_empty_folder_or_a_run_s_own(tmp_path, capsys):
    argv = lambda out, *more: ["--out", str(out), "--quiet", "--total-timesteps", str(64 + 128),
                               *TINY_FLAGS, *more]
    user = tmp_path / "proj"   # a user's folder: its config.json is no run's
    user.mkdir()
    (user / "config.json").write_text('{"my": 1}')
    (user / "eval.json").write_text("x")
    for more in ((), ("--overwrite",)):
        assert agv.main(argv(user, *more)) == 1
        assert "config.json is not a run's settings" in one_error_line(capsys)
        assert files_of(user) == {"config.json": b'{"my": 1}', "eval.json": b"x"}   # no lock
    run = tmp_path / "run"   # a run's folder, and a user's notes beside it
    assert agv.main(argv(run)) == 0
    capsys.readouterr()
    (run / "notes.tmp").write_text("mine")
    before = files_of(run)
    assert agv.main(argv(run, "--overwrite")) == 1
    assert "holds what no run writes (notes.tmp)" in one_error_line(capsys)
    assert files_of(run) == before
    # a run stopped before its first iteration: the same command takes its folder again
    (run / "notes.tmp").unlink()
    for name in ("model.pt", "model_25pct.pt", "model_50pct.pt", "model_75pct.pt", "curves.png"):
        (run / name).unlink(missing_ok=True)
    (run / "metrics.csv").write_text(agv.metrics_line(None))
    assert agv.main(argv(run)) == 0


def test_the_study_trains_afresh_only_a_folder_that_is_its_own_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = agv.Config(**{**TINY, "total_timesteps": 64 + 128})
    study = agv.study_runs(cfg, "simple_static", 1)["rnd_ppo"][0]
    out = tmp_path / study.out
    assert agv.run_status(study) == "new"   # no folder yet
    agv.run(dataclasses.replace(study, lr=1e-3), quiet=True)   # another run in its place
    (out / "model.pt").unlink()
    assert "holds a run with other settings: lr 0.001, not 0.0003" in agv.run_status(study)
    for name in list(os.listdir(out)):
        (out / name).unlink()
    (out / "config.json").write_text('{"my": 1}')   # a user's file
    assert "is not a run's settings" in agv.run_status(study)
    (out / "config.json").unlink()
    agv.run(study, quiet=True)                      # its own run, model.pt lost: trained again
    (out / "model.pt").unlink()
    assert agv.run_status(study) == "new"


def test_a_resume_is_recorded_with_its_step_and_the_study_s_table_counts_resumed_runs(
        finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    assert agv.resumed_at(run) == []   # trained straight through
    step = torch.load(run / "model.pt", weights_only=True)["global_step"]
    for total in (step + 128, step + 256):
        assert agv.main(["--resume", str(run / "model.pt"), "--total-timesteps", str(total),
                         "--quiet"]) == 0
    assert json.loads((run / "resumes.json").read_text()) == {"resumed_at": [step, step + 128]}
    assert agv.own_file("resumes.json")
    row = dict(scene="s", algo="rnd_ppo", seeds=2, budget=1e6, paper=None, fell=0,
               final_return=4.0, final_len=100, success=0.8, random=0.1,
               solved=[None, None], area=[1.0, 1.0])
    assert "resumed" not in agv.results_markdown([row])
    assert "Runs resumed after a stop: 1 of 2 (resumes.json)." in agv.results_markdown(
        [dict(row, resumed=1)])


def test_a_metrics_csv_that_lost_its_last_row_is_named_so(finished_run, tmp_path, capsys):
    run = copy_run(finished_run, tmp_path / "run")
    lines = (run / "metrics.csv").read_text().splitlines(keepends=True)
    (run / "metrics.csv").write_text("".join(lines[:-1]))
    before = files_of(run)
    assert agv.main(["--resume", str(run / "model.pt"), "--total-timesteps", "5000",
                     "--quiet"]) == 1
    err = one_error_line(capsys)
    assert "the file lost its last rows" in err and "not this directory's run" not in err
    assert files_of(run) == before


def test_a_run_with_snapshots_but_no_model_pt_is_told_to_resume_its_latest(finished_run,
                                                                             tmp_path, capsys):
    run = copy_run(finished_run, tmp_path / "run")
    (run / "model.pt").unlink()
    argv = ["--out", str(run), "--quiet", "--total-timesteps", str(64 + 8 * 128), *TINY_FLAGS]
    before = files_of(run)
    assert agv.main(argv) == 1
    err = one_error_line(capsys)
    assert f"continue it with --resume {run / 'model_75pct.pt'}" in err
    assert "(--overwrite would delete it)" in err
    assert files_of(run) == before
    assert agv.main(["--resume", str(run / "model_75pct.pt"), "--quiet"]) == 0


def test_a_new_run_refuses_a_folder_that_holds_a_run(finished_run, tmp_path, capsys):
    run = copy_run(finished_run, tmp_path / "b")
    before = files_of(run)
    argv = ["--out", str(run), "--quiet"] + [f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]
    assert agv.main(argv + ["--total-timesteps", "500"]) == 1
    err = one_error_line(capsys)
    assert "already holds a run" in err and "--resume" in err and "--overwrite" in err
    assert files_of(run) == before                       # untouched, byte for byte
    assert agv.main(argv + ["--total-timesteps", "500", "--overwrite"]) == 0
    rows = agv.read_metrics(run / "metrics.csv")
    assert [r["global_step"] for r in rows] == [64 + 128 * k for k in range(1, 5)]
    snapshots = list(run.glob("model_*pct.pt"))   # the old ones gone, three new ones its own
    assert len(snapshots) == 3 and all(
        torch.load(p, weights_only=True)["global_step"] <= 576 for p in snapshots)


def test_resume_goes_on_in_the_folder_of_its_model_pt(finished_run, tmp_path, monkeypatch):
    run = copy_run(finished_run, tmp_path / "x")
    monkeypatch.chdir(run)                                # `cd runs/x && ... --resume model.pt`
    assert agv.main(["--resume", "model.pt", "--total-timesteps", str(64 + 10 * 128),
                     "--quiet"]) == 0
    assert not (run / "runs").exists()
    assert agv.read_metrics(run / "metrics.csv")[-1]["global_step"] == 64 + 10 * 128


def test_resume_from_a_snapshot_refuses_to_rewind_its_run(finished_run, tmp_path, capsys):
    run = copy_run(finished_run, tmp_path / "r")
    before = files_of(run)
    assert agv.main(["--resume", str(run / "model_25pct.pt"), "--quiet"]) == 1
    assert "went on to step 1,088" in one_error_line(capsys)
    assert files_of(run) == before
    assert agv.main(["--resume", str(run / "model.pt"), "--quiet"]) == 1   # finished: say how
    assert "give a larger --total-timesteps" in one_error_line(capsys)
    assert files_of(run) == before


def test_the_learning_rate_stays_or_with_lr_decay_falls_linearly_to_0(tmp_path):
    """Line 4's schedule: each iteration's lr (metrics.csv) is lr itself by default, and
    lr x (1 - its first step / total) with --lr-decay (lr)."""
    for decay in ("lr", "off"):
        cfg = tiny_config(tmp_path / str(decay), lr_decay=decay)
        rows = agv.read_metrics(os.path.join(agv.run(cfg, quiet=True), "metrics.csv"))
        assert len(rows) == 3
        for r in rows:   # 128 decisions per iteration; the lr is the one it started with
            share = 1 - (r["global_step"] - 128) / cfg.total_timesteps if decay == "lr" else 1.0
            assert r["lr"] == pytest.approx(cfg.lr * share, rel=1e-6)
    assert rows[-1]["lr"] == cfg.lr   # the last iteration of a constant schedule: no decay


def test_lr_decay_ml_agents_also_decays_epsilon_and_the_entropy_weight_to_its_floors(
        tmp_path, monkeypatch):
    """ML-Agents' DecayedValue: (x - floor) x (1 - step / total) + floor, for the step size
    (floor 1e-10), Eq. (6)'s epsilon (0.1) and the entropy weight (1e-5); by hand at 3/4."""
    cfg = agv.Config(lr_decay="ml-agents", total_timesteps=1000, lr=4e-4, clip_eps=0.3,
                     ent_coef=0.02)
    lr, eps, ent = agv.schedule(cfg, 750)
    assert lr == pytest.approx((4e-4 - 1e-10) / 4 + 1e-10, rel=1e-12)
    assert eps == pytest.approx(0.2 / 4 + 0.1) and ent == pytest.approx((0.02 - 1e-5) / 4 + 1e-5)
    assert agv.schedule(cfg, 0) == pytest.approx((4e-4, 0.3, 0.02))
    assert agv.schedule(dataclasses.replace(cfg, lr_decay="lr"), 750) == pytest.approx(
        (1e-4, 0.3, 0.02))   # the step size alone
    # and train() hands each iteration's values to every minibatch's loss
    seen, real = [], agv.total_loss
    monkeypatch.setattr(agv, "total_loss", lambda agent, mb, cfg, eps, ent: seen.append(
        (eps, ent)) or real(agent, mb, cfg, eps, ent))
    cfg = tiny_config(tmp_path, lr_decay="ml-agents")
    rows = agv.read_metrics(os.path.join(agv.run(cfg, quiet=True), "metrics.csv"))
    per_iteration = len(seen) // len(rows)
    for k, r in enumerate(rows):
        want = agv.schedule(cfg, r["global_step"] - 128)
        assert r["lr"] == pytest.approx(want[0], rel=1e-6)
        assert set(seen[k * per_iteration:(k + 1) * per_iteration]) == {want[1:]}
    assert seen[0][0] > seen[-1][0] > 0.1 and seen[0][1] > seen[-1][1] > 1e-5


def test_a_run_from_before_the_modes_reads_its_false_and_true_as_off_and_the_first_mode(
        tmp_path):
    out = agv.run(tiny_config(tmp_path, total_timesteps=64 + 128), quiet=True)
    for path in (os.path.join(out, "config.json"),):   # as the version before the modes wrote
        with open(path) as f:
            saved = json.load(f)
        with open(path, "w") as f:
            json.dump({**saved, "adv_norm": False, "lr_decay": True}, f)
    ckpt = torch.load(os.path.join(out, "model.pt"), weights_only=True)
    ckpt["config"].update(adv_norm=False, lr_decay=True)
    torch.save(ckpt, os.path.join(out, "model.pt"))
    cfg = agv.Config(**agv.read_config(os.path.join(out, "config.json")))
    assert (cfg.adv_norm, cfg.lr_decay) == ("off", "lr")
    loaded = agv.load_checkpoint(os.path.join(out, "model.pt"))["config"]
    assert agv.Config(**loaded).adv_norm == "off"
    assert agv.main(["--resume", os.path.join(out, "model.pt"), "--total-timesteps",
                     str(64 + 2 * 128), "--quiet"]) == 0
    with open(os.path.join(out, "config.json")) as f:
        assert json.load(f)["adv_norm"] == "off"
    parse = lambda *argv: vars(agv.build_parser().parse_args(list(argv)))
    assert parse("--adv-norm")["adv_norm"] == "minibatch" and parse("--lr-decay")["lr_decay"] == "lr"
    assert parse("--adv-norm", "ml-agents")["adv_norm"] == "ml-agents"
    with pytest.raises(ValueError, match="unknown lr_decay 'cosine'; valid: off, lr, ml-agents"):
        agv.validate(agv.Config(lr_decay="cosine"))


def test_extending_a_run_follows_the_new_length_and_renames_old_snapshots(tmp_path):
    run = tmp_path / "e"   # lr_decay: a schedule that depends on the length
    agv.run(tiny_config(run, total_timesteps=64 + 8 * 128, lr_decay="lr"), quiet=True)
    old = agv.read_metrics(run / "metrics.csv")
    step0 = old[-1]["global_step"]
    steps = {p.name: torch.load(p, weights_only=True)["global_step"]
             for p in run.glob("model_*pct.pt")}
    cfg = agv.Config(**{**torch.load(run / "model.pt", weights_only=True)["config"],
                        "total_timesteps": 64 + 16 * 128, "out": str(run)})
    agv.run(cfg, resume=str(run / "model.pt"), quiet=True)
    rows = agv.read_metrics(run / "metrics.csv")
    for r in rows[len(old):]:   # as if planned that long: lr of the new length's schedule
        assert r["lr"] == pytest.approx(cfg.lr * (1 - (r["global_step"] - 128) /
                                                  cfg.total_timesteps), rel=1e-5)
    for name, step in steps.items():                # kept, under a name that says their step
        assert torch.load(run / f"model_step{step}.pt", weights_only=True)["global_step"] == step
    # 25 % and 50 % of the new length lie before step0: those snapshots cannot be taken again
    assert not (run / "model_25pct.pt").exists() and not (run / "model_50pct.pt").exists()
    assert torch.load(run / "model_75pct.pt", weights_only=True)["global_step"] >= \
        0.75 * cfg.total_timesteps > step0


def test_a_run_of_a_users_scene_resumes_from_the_layout_in_its_checkpoint(tmp_path, monkeypatch):
    room = agv.Scene("my_room", 10.0, (-2.5, -2.5), ((2.5, 2.5),), (), 200, 10.0)
    monkeypatch.setitem(agv.SCENES, "my_room", room)
    cfg = tiny_config(tmp_path, scene="my_room")
    agv.run(cfg, quiet=True)
    monkeypatch.delitem(agv.SCENES, "my_room")           # a new process: only the file's scenes
    assert agv.main(["--resume", str(tmp_path / "model.pt"), "--total-timesteps", "1000",
                     "--quiet"]) == 0
    assert agv.load_policy(str(tmp_path / "model.pt"))[1] == room


def test_steps_past_a_million_stay_exact_integers_through_resume(finished_run, tmp_path):
    row = dict.fromkeys(agv.METRICS, 0.5) | dict(global_step=1_002_048, episodes=100)
    line = agv.metrics_line(row)
    assert line.startswith("1002048,") and ",100," in line
    run = copy_run(finished_run, tmp_path / "run")   # moved on by a million steps, then resumed
    ckpt = torch.load(run / "model.pt", weights_only=True)
    ckpt["global_step"] += 1_000_000
    ckpt["config"]["total_timesteps"] += 1_000_000
    torch.save(ckpt, run / "model.pt")
    rows = agv.read_metrics(run / "metrics.csv")
    text = "".join(agv.metrics_line(r | dict(global_step=r["global_step"] + 1_000_000))
                   for r in rows)
    (run / "metrics.csv").write_text(agv.metrics_line(None) + text)
    total = ckpt["global_step"] + 128
    agv.run(agv.Config(**{**ckpt["config"], "total_timesteps": total, "out": str(run)}),
            resume=str(run / "model.pt"), quiet=True)
    after = (run / "metrics.csv").read_text().splitlines()
    assert after[1:len(rows) + 1] == text.splitlines() and after[-1].startswith(f"{total},")
    assert agv.read_metrics(run / "metrics.csv")[-1]["global_step"] == total


def damaged(kind, good, path):
    """Write a model.pt damaged in one way."""
    ckpt = torch.load(good, weights_only=True)
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("this is not a checkpoint\n")
    elif kind == "truncated":                             # head -c 1000 model.pt
        path.write_bytes(good.read_bytes()[:1000])
    elif kind == "pickled module":                        # code, refused by weights_only
        torch.save(torch.nn.Linear(2, 2), path)
    elif kind == "missing keys":
        torch.save({"agent": ckpt["agent"]}, path)
    elif kind == "unknown setting":
        torch.save({**ckpt, "config": {**ckpt["config"], "warp_drive": 1}}, path)
    elif kind == "sizes do not match":
        torch.save({**ckpt, "config": {**ckpt["config"], "hidden": 64}}, path)
    return str(path)


BAD_FILES = ["empty", "text", "truncated", "pickled module", "missing keys", "unknown setting",
             "sizes do not match"]


@pytest.mark.parametrize("kind", BAD_FILES)
def test_a_bad_model_file_gets_one_line_for_eval_and_resume(kind, finished_run, tmp_path, capsys):
    path = damaged(kind, finished_run / "model.pt", tmp_path / "model.pt")
    for action in (["--eval", path], ["--resume", path, "--total-timesteps", "5000"]):
        assert agv.main(action) == 1, (kind, action)
        assert path in one_error_line(capsys)
    assert sorted(os.listdir(tmp_path)) == ["model.pt"]   # nothing written beside it


def test_a_model_of_the_flat_adam_of_an_older_version_evaluates_and_is_refused_a_resume(
        finished_run, tmp_path, capsys):
    """A model.pt from before torch.optim.Adam holds that version's own flat Adam (steps, lr,
    and the moments m and v): its policy evaluates, and a resume is refused in one line that
    says where it came from, the file left as it was."""
    run = copy_run(finished_run, tmp_path / "old")
    ckpt = torch.load(run / "model.pt", weights_only=True)
    old = {}
    for name in ("opt", "rnd_opt"):
        moments = list(ckpt[name]["state"].values())
        old[name] = {"steps": int(moments[0]["step"]), "lr": ckpt[name]["param_groups"][0]["lr"],
                     "m": [m["exp_avg"] for m in moments], "v": [m["exp_avg_sq"] for m in moments]}
    torch.save({**ckpt, **old}, run / "model.pt")
    assert agv.main(["--eval", str(run / "model.pt"), "--episodes", "1"]) == 0
    capsys.readouterr()
    before = files_of(run)
    assert agv.main(["--resume", str(run / "model.pt"), "--total-timesteps",
                     str(ckpt["global_step"] + 128), "--quiet"]) == 1
    assert "was written by an older version of rnd_ppo_agv.py" in one_error_line(capsys)
    assert files_of(run) == before
    agent, _ = agv.make_networks(agv.Config(**ckpt["config"]))
    opt = torch.optim.Adam(agent.parameters(), fused=True)
    with pytest.raises(ValueError, match="other shapes"):   # moments of another network
        moments = {"state": {i: {"exp_avg": m, "exp_avg_sq": m} for i, m in
                             enumerate(reversed(old["opt"]["m"]))}}
        agv.load_state(opt, dict(opt.state_dict(), **moments))


def test_a_full_disk_is_named_and_keeps_the_previous_file(tmp_path):
    path = tmp_path / "model.pt"
    path.write_bytes(b"last good")

    def fill_up(f):
        f.write(b"x" * 4096)
        raise OSError(agv.errno.ENOSPC, "No space left on device")
    with pytest.raises(agv.RunError, match="no space left on the device; the previous file is kept"):
        agv.write_atomic(str(path), fill_up)
    assert path.read_bytes() == b"last good" and os.listdir(tmp_path) == ["model.pt"]


def write_many(path, text, n=200):
    for _ in range(n):
        agv.write_atomic(path, lambda f: f.write(text.encode()))


def test_two_writers_of_one_file_never_share_a_temporary_file(tmp_path):
    import multiprocessing
    path = str(tmp_path / "metrics.csv")
    texts = ["a" * 100_000, "b" * 100_000]
    ctx = multiprocessing.get_context("fork")   # two processes of one pid space, started fast
    procs = [ctx.Process(target=write_many, args=(path, t)) for t in texts]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert [p.exitcode for p in procs] == [0, 0]          # neither died mid-rename
    assert open(path).read() in texts and os.listdir(tmp_path) == ["metrics.csv"]


def test_refused_settings_leave_the_run_untouched(finished_run, tmp_path, capsys):
    run = copy_run(finished_run, tmp_path / "s")
    before = files_of(run)
    for argv in (["--seed", "-1"], ["--total-timesteps", "1000"]):
        with pytest.raises(SystemExit):
            agv.main(argv + ["--out", str(run), "--overwrite"])
        capsys.readouterr()
        assert files_of(run) == before
    for bad in (dict(total_timesteps="100"), dict(seed=1.5), dict(num_envs=True),
                dict(beta="0.5")):                        # from Python, the same refusal
        name = next(iter(bad))
        with pytest.raises(ValueError, match=f"{name} must be of type"):
            agv.run(agv.Config(**{**dataclasses.asdict(tiny_config(run)), **bad}),
                      overwrite=True)
        assert files_of(run) == before


def test_ctrl_c_before_the_first_iteration_says_nothing_was_saved(tmp_path, monkeypatch):
    def interrupted_at_once(*args):   # a second Ctrl-C during the warm-up
        raise KeyboardInterrupt
        yield
    monkeypatch.setattr(agv, "train", interrupted_at_once)
    with pytest.raises(agv.Interrupted, match="no iteration had finished"):
        agv.run(tiny_config(tmp_path), quiet=True)
    assert not (tmp_path / "model.pt").exists()


# =============================================================================================
# The study (--compare)
# =============================================================================================

def test_run_status_tells_done_partial_and_new(tmp_path, monkeypatch):
    cfg = tiny_config(tmp_path, total_timesteps=64 + 3 * 128)
    assert agv.run_status(cfg) == "new"
    real = agv.RunFiles.log

    def log_then_ctrl_c(*args):   # one Ctrl-C arrives at the end of the first iteration
        real(*args)
        if not hasattr(log_then_ctrl_c, "sent"):
            log_then_ctrl_c.sent = os.kill(os.getpid(), signal.SIGINT)
    monkeypatch.setattr(agv.RunFiles, "log", log_then_ctrl_c)
    with pytest.raises(agv.Interrupted, match="continue with"):
        agv.run(cfg, quiet=True)
    assert agv.read_metrics(os.path.join(cfg.out, "metrics.csv"))[-1]["global_step"] == 64 + 128
    assert agv.run_status(cfg) == "partial"
    monkeypatch.setattr(agv.RunFiles, "log", real)
    agv.run(cfg, resume=os.path.join(cfg.out, "model.pt"), quiet=True)
    assert agv.run_status(cfg) == "done"
    assert "other settings than the study's: beta 2.0, not 0.3" in agv.run_status(
        dataclasses.replace(cfg, beta=0.3))   # not its run: refused by the study, never counted


def test_intervals_are_wilson_s_and_a_bootstrap_of_the_median():
    # Wilson's 95 % score interval (Newcombe 1998, Table I: 0/10 -> 0-0.2775, 1/10 ->
    # 0.0179-0.4042, 8/10 -> 0.4902-0.9433)
    for k, n, low, high in ((0, 10, 0.0, 0.2775), (1, 10, 0.0179, 0.4042), (8, 10, 0.4902, 0.9433)):
        np.testing.assert_allclose(agv.wilson(k, n), (low, high), atol=1e-4)
    bootstrap_median = lambda values: agv.bootstrap(lambda a: np.median(a, -1), values,
                                                    method="inverted_cdf")   # results_markdown's
    median, low, high = bootstrap_median([1.0, 2.0, 3.0, 4.0, 5.0])
    assert median == 3.0 and 1.0 <= low < 3.0 < high <= 5.0
    assert bootstrap_median([7.0] * 5) == (7.0, 7.0, 7.0)   # no spread, no interval
    assert bootstrap_median([1.0, math.inf, math.inf])[0] == math.inf


def test_solved_is_the_first_return_of_4_8_over_a_full_window_of_100_episodes():
    row = lambda step, episodes, ret: dict(global_step=step, wall_s=step / 10, episodes=episodes,
                                           return_mean=ret)
    rows = [row(1, 100, 4.79), row(2, 99, 4.95), row(3, 100, 4.80), row(4, 100, 4.9)]
    assert agv.solved_at(rows) == (3, 0.3)   # not 4.79; not a window of 99 episodes
    assert agv.solved_at(rows[:2]) is None


def test_the_score_of_the_whole_curve_counts_a_row_before_any_episode_as_minus_1():
    rows = [dict(episodes=0, return_mean=math.nan), dict(episodes=3, return_mean=2.0),
            dict(episodes=9, return_mean=4.0), dict(episodes=20, return_mean=4.9)]
    assert agv.curve_area(rows) == pytest.approx((-1 + 2 + 4 + 4.9) / 4)
    # its bootstrap over runs: the mean of the runs' scores, within the runs' range
    value, low, high = agv.bootstrap(lambda a: a.mean(-1), [1.0, 2.0, 6.0])
    assert value == 3.0 and 1.0 <= low < 3.0 < high <= 6.0


def test_the_probability_of_improvement_by_hand():
    inf = math.inf
    # pairs (1, 2), (1, 3), (2, 2), (2, 3): sooner, sooner, a tie, sooner
    assert agv.improvement([1, 2], [2, 3]) == pytest.approx(3.5 / 4)
    assert agv.improvement([inf], [inf]) == 0.5             # two that never got there tie
    assert agv.improvement([100, inf], [inf, inf]) == 0.75  # one always sooner, one always tied
    assert agv.improvement([5, 7], [1, 2]) == 0.0
    # the interval resamples each arm's runs within it: all sooner, so it cannot move
    assert agv.bootstrap(agv.improvement, [1, 2, 3], [inf, inf, 9]) == (1.0, 1.0, 1.0)
    value, low, high = agv.bootstrap(agv.improvement, [1, inf, 3, inf], [2, inf, 4, 5])
    # 1 is sooner than all 4; 3 than inf, 4 and 5; each inf ties the one inf: (4 + 3 + 2 x 0.5)
    assert value == (4 + 3 + 2 * 0.5) / 16
    assert 0 <= low < value < high <= 1
    # the study's table: one row per scene, the pairs it weighs
    row = lambda algo, solved: dict(scene="s", algo=algo, solved=solved)
    table = agv.improvement_markdown([row("ppo", [None, None]), row("rnd_ppo", [(10, 0), None]),
                                      row("rnd_ppo_count", [(5, 0), (20, 0)])])
    assert "| s | 0.75 (" in table   # rnd_ppo sooner than ppo: (10, inf) beats 1 + ties 0.5
    assert table.splitlines()[2].split(" | ")[2].startswith("0.75")   # the count: 3 of 4


def test_the_study_gives_every_arm_the_same_seeds_1_to_10(tmp_path):
    runs = agv.study_runs(agv.Config(total_timesteps=agv.STUDY_STEPS), "complex_static",
                          agv.STUDY_SEEDS)
    assert set(runs) == set(agv.ALGOS)
    assert {algo: [c.seed for c in cs] for algo, cs in runs.items()} == {
        algo: list(range(1, 11)) for algo in agv.ALGOS}


def test_results_table_counts_failed_seeds_in_the_median_and_runs_that_fell_back():
    row = dict(scene="s", algo="rnd_ppo", seeds=5, budget=1e6, paper=None, fell=1,
               final_return=4.0, final_len=100, success=0.8, random=0.1,
               solved=[(0.2e6, 1), (0.4e6, 1), None, (0.3e6, 1), None], area=[2.0] * 5)
    line = agv.results_markdown([row]).splitlines()[2]
    assert "| 2.00 (2.00 to 2.00) |" in line   # the curve's score: the same in every run
    # median of 0.2, 0.3, 0.4, inf, inf; resampled seeds put it anywhere from 0.2 to inf
    assert "| 3/5 (23%-88%) | 0.40M (0.20M to >1M) |" in line and "| 1 |" in line
    row["solved"] = [(0.2e6, 1), None, None, (0.3e6, 1), None]
    assert "| 2/5 (12%-77%) | >1M (0.20M to >1M) |" in agv.results_markdown([row])
    row["solved"] = [None] * 5
    assert "| 0/5 (0%-43%) | - (none within 1M) |" in agv.results_markdown([row])
    # the paper column: its figure's step, "not within 1M" where its curve never got there,
    # "not in the paper" for our own scene; complex_static's is at 4.85, the paper's text says
    assert "| the paper's figure |" in agv.results_markdown([row])
    for scene, paper, says in (("complex_static", 0.2e6, "| 0.20M, at 4.85 |"),
                               ("simple_static", 0.18e6, "| 0.18M |"),
                               ("complex_dynamic", None, "| not within 1M |"),
                               ("warehouse_maze", None, "| not in the paper |")):
        assert says in agv.results_markdown([{**row, "scene": scene, "paper": paper}])


@pytest.fixture(scope="module")
def one_study(tmp_path_factory):
    """--compare of one scene, the three arms on seed 1, run once by study() in a folder of its
    own with a README: (that folder, its Config, what it printed). The tests below read it, or
    take apart a copy of its runs (study_folders)."""
    root, printed = tmp_path_factory.mktemp("study"), io.StringIO()
    (root / "README.md").write_text("<!-- results:start -->\nold\n<!-- results:end -->\n")
    given = {**TINY, "total_timesteps": 64 + 128, "scene": "simple_static"}
    with contextlib.chdir(root), contextlib.redirect_stdout(printed):
        agv.study(given, seeds=1, jobs=2)
    return root, agv.Config(**given), printed.getvalue()


def study_folders(tmp_path, monkeypatch, one_study):
    """A copy of one_study's run folders in tmp_path, the working directory."""
    root, cfg, _ = one_study
    shutil.copytree(root / "runs", tmp_path / "runs")
    monkeypatch.chdir(tmp_path)
    return cfg, {a: type(tmp_path)("runs", f"simple_static__{a}__s1{agv.study_tag(cfg)}")
                 for a in agv.ALGOS}   # relative, as the study names them


@slow
def test_compare_trains_the_three_arms_then_reuses_them(tmp_path, monkeypatch, capsys, one_study):
    root, cfg, printed = one_study
    assert "3 runs trained, 0 reused" in printed
    tag = agv.study_tag(cfg)   # settings other than the study's: their own run directories
    assert tag.startswith("__total_timesteps192") and agv.study_tag(
        agv.Config(total_timesteps=agv.STUDY_STEPS)) == ""
    study_folders(tmp_path, monkeypatch, one_study)   # a copy, its files' times kept
    runs = [tmp_path / "runs" / f"simple_static__{a}__s1{tag}" for a in agv.ALGOS]
    stamps = [(r / "model.pt").stat().st_mtime_ns for r in runs]
    assert all((r / "eval.json").exists() for r in runs)   # evaluated once, in the pool
    # a study of another number of seeds draws its own figures, beside the README's
    assert agv.figure_tag(cfg, 1) == tag + "__1seeds" and agv.figure_tag(cfg, 10) == tag
    assert (root / "figures" / f"simple_static{tag}__1seeds_curves.png").exists()
    assert not (root / "figures" / f"simple_static{tag}_curves.png").exists()
    rows = agv.compare(cfg, ["simple_static"], seeds=1, jobs=2)
    assert "0 runs trained, 3 reused" in capsys.readouterr().out
    assert [(r / "model.pt").stat().st_mtime_ns for r in runs] == stamps
    assert [r["algo"] for r in rows] == ["ppo", "rnd_ppo", "rnd_ppo_count"]
    table = agv.results_markdown(rows)
    assert "| simple_static | ppo | 0/1 (0%-79%) | - (none within" in table and "0.39M" in table
    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- results:start -->\nold\n<!-- results:end -->\nrest\n")
    agv.write_readme_results(table, str(readme))
    text = readme.read_text()
    assert "old" not in text and table in text and text.startswith("intro") and "rest" in text


@slow
def test_a_study_of_one_scene_keeps_its_table_apart_and_leaves_the_readme(one_study):
    root, cfg, out = one_study
    tag = agv.study_tag(cfg) + "__1seeds__simple_static"
    assert (root / "figures" / f"results{tag}.md").read_text().startswith("| scene |")
    assert "old" in (root / "README.md").read_text()
    lines = out.splitlines()   # where it stands, before the table: a line per run
    table = lines.index(next(line for line in lines if line.startswith("| scene |")))
    done = [line for line in lines[:table] if line.startswith("[")]
    assert [line[:9] for line in done] == ["[1/3 done", "[2/3 done", "[3/3 done"] and "ETA" in done[-1]
    assert all("simple_static" in line and "seed 1" in line for line in done)
    assert "3 runs, 0 of them done before" in out and "nan" not in out.lower()


@slow
def test_training_snapshots_trajectories_and_novelty_map(tmp_path, monkeypatch):
    room = agv.Scene("room", 10.0, (-2.5, -2.5), ((2.5, 2.5),), ((-1.0, 0.0, 1.0, 1.0),), 40, 10.0)
    monkeypatch.setitem(agv.SCENES, "room", room)
    out = agv.run(tiny_config(tmp_path, scene="room", total_timesteps=64 + 4 * 128), quiet=True)
    for pct in agv.SNAPSHOTS:
        ckpt = torch.load(os.path.join(out, f"model_{pct}pct.pt"), weights_only=True)
        assert ckpt["global_step"] >= pct / 100 * (64 + 4 * 128)
    xs, zs, r_i, scene = agv.novelty(os.path.join(out, "model.pt"), grid=20)
    assert r_i.shape == (20, 20) and scene == room
    np.testing.assert_array_equal(r_i, agv.novelty(os.path.join(out, "model.pt"), grid=20)[2])
    assert np.isnan(r_i).any() and (r_i[~np.isnan(r_i)] > 0).all()   # NaN inside the shelf
    agv.plot_training_trajectories([("rnd_ppo", out)], str(tmp_path / "t.png"), episodes=2)
    figures, real_save = [], agv.save_figure
    monkeypatch.setattr(agv, "save_figure", lambda fig, *a, **k: (figures.append(fig),
                                                                  real_save(fig, *a, **k)))
    agv.plot_novelty_maps(out, str(tmp_path / "n.png"))
    assert (tmp_path / "t.png").stat().st_size > 0 and (tmp_path / "n.png").stat().st_size > 0
    images = [im for ax in figures[0].axes for im in ax.get_images()]   # one per panel
    assert len(images) == 4 and len({id(im.norm) for im in images}) == 1   # one shared scale
    assert isinstance(images[0].norm, agv.pyplot().matplotlib.colors.LogNorm)
    assert images[0].norm.vmax == max(np.nanmax(im.get_array()) for im in images)


# =============================================================================================
# The README's quick commands work as written
# =============================================================================================
README = os.path.join(os.path.dirname(os.path.abspath(agv.__file__)), "README.md")
QUICK_COMMANDS = [
    "python rnd_ppo_agv.py --help",
    "python rnd_ppo_agv.py --plot-scenes",
    "python rnd_ppo_agv.py --scene simple_static --total-timesteps 8192 --out runs/smoke --quiet",
    "python rnd_ppo_agv.py --eval runs/smoke/model.pt --episodes 4 --render",
]


def test_the_readme_is_a_class_read_with_the_research_record_one_link_away():
    text = open(README).read()
    assert len(text.split()) <= 4000 and len(text.splitlines()) <= 450   # twenty minutes
    record = os.path.join(os.path.dirname(README), "figures", "research.md")
    assert "figures/research.md" in text and os.path.exists(record)
    # history lives in git and the research record: no commit hash in the README
    assert not [w for w in text.split() if len(w.strip("`(),.;:")) in (7, 40)
                and all(c in "0123456789abcdef" for c in w.strip("`(),.;:"))
                and any(c.isdigit() for c in w) and any(c.isalpha() for c in w)]


@slow
def test_readme_quick_commands_run_as_written(tmp_path, monkeypatch, capsys):
    text = open(README).read()
    monkeypatch.chdir(tmp_path)
    for command in QUICK_COMMANDS:
        assert command in text, f"README no longer shows: {command}"
        argv = command.split()[2:]
        if argv == ["--help"]:
            with pytest.raises(SystemExit) as e:
                agv.main(argv)
            assert e.value.code == 0
        else:
            assert agv.main(argv) == 0, command
    out = capsys.readouterr().out
    assert "--n-pre N_PRE" in out and "success rate" in out
    assert (tmp_path / "figures" / "scene_complex_dynamic.png").exists()
    assert (tmp_path / "runs" / "smoke" / "trajectories.png").exists()


def test_readme_scene_example_trains(tmp_path, monkeypatch):
    text = open(README).read()
    code = text.split("```python\n", 1)[1].split("```", 1)[0]
    assert "agv.Scene(" in code and "agv.run(" in code
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(agv, "SCENES", dict(agv.SCENES))   # the example registers a scene
    short = code.replace("total_timesteps=200_000", "total_timesteps=4096, num_envs=4, "
                                                    "batch_size=64, warmup_steps=64")
    assert short != code
    exec(short, {"__name__": "readme_example"})   # its import finds this very module
    assert (tmp_path / "runs" / "my_aisle__rnd_ppo__s1" / "model.pt").exists()


def test_checkpoint_holds_only_plain_types(tmp_path):
    out = agv.run(tiny_config(tmp_path, total_timesteps=64 + 128), quiet=True)
    ckpt = torch.load(os.path.join(out, "model.pt"), weights_only=True)

    def walk(x, path):
        if isinstance(x, dict):
            for k, v in x.items():
                assert isinstance(k, (str, int)), path
                walk(v, f"{path}.{k}")
        elif isinstance(x, (list, tuple)):
            assert isinstance(x, list), path
            for i, v in enumerate(x):
                walk(v, f"{path}[{i}]")
        else:
            assert x is None or isinstance(x, (torch.Tensor, bool, int, float, str)), path
    walk(ckpt, "ckpt")


# What happens when ... a second process, a signal, another run's checkpoint, a damaged file

def test_a_second_writer_of_a_run_is_refused_naming_the_first_and_a_dead_one_blocks_no_one(
        tmp_path, monkeypatch, capsys):
    cfg, real, refusals = tiny_config(tmp_path / "run"), agv.train, []

    def second_writer_meanwhile(*args):   # while the first run trains, a second one starts
        for record in real(*args):
            try:
                agv.run(dataclasses.replace(cfg, seed=2), overwrite=True, quiet=True)
            except agv.RunError as e:
                refusals.append(str(e))
            yield record
    monkeypatch.setattr(agv, "train", second_writer_meanwhile)
    agv.run(cfg, quiet=True)
    assert refusals and all(f"another process (pid {os.getpid()})" in r for r in refusals)
    assert agv.read_metrics(tmp_path / "run" / "metrics.csv")[0]["global_step"] == 64 + 128
    monkeypatch.setattr(agv, "train", real)
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, sys, time; f = open(sys.argv"
                               "[1], 'a+'); fcntl.flock(f, fcntl.LOCK_EX); print(1, flush=True); "
                               "time.sleep(60)", str(tmp_path / "run" / agv.LOCK)],
                              stdout=subprocess.PIPE, text=True)
    holder.stdout.readline()   # it holds the lock
    assert agv.main(["--resume", str(tmp_path / "run" / "model.pt"), "--total-timesteps",
                     str(64 + 4 * 128), "--quiet"]) == 1
    assert "is being written by another process" in one_error_line(capsys)
    holder.kill()   # kill -9: the kernel releases its lock
    holder.wait()
    assert agv.main(["--resume", str(tmp_path / "run" / "model.pt"), "--total-timesteps",
                     str(64 + 4 * 128), "--quiet"]) == 0


def signal_during(monkeypatch, when, *signals):
    """Send `signals` to this process at the first call of agv.`when` (a slow one)."""
    real, sent = getattr(agv, when), []

    def slowed(*args, **kw):
        if not sent:
            for s in signals:
                sent.append(os.kill(os.getpid(), s))
                time.sleep(0.03)
        time.sleep(0.1)
        return real(*args, **kw)
    monkeypatch.setattr(agv, when, slowed)


def test_a_second_ctrl_c_during_the_last_save_waits_for_it(tmp_path, monkeypatch, capsys):
    real_train = agv.train

    def ctrl_c_after_one_iteration(*args):
        for record in real_train(*args):
            signal_during(monkeypatch, "write_atomic", signal.SIGINT)   # in the final save
            os.kill(os.getpid(), signal.SIGINT)
            yield record
    monkeypatch.setattr(agv, "train", ctrl_c_after_one_iteration)
    handlers = {s: signal.getsignal(s) for s in agv.STOP_SIGNALS}
    assert agv.main(["--out", str(tmp_path), "--quiet", "--total-timesteps", "100000",
                     *[f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]]) == 130
    assert {s: signal.getsignal(s) for s in agv.STOP_SIGNALS} == handlers   # as main() found them
    assert "continue with" in capsys.readouterr().err
    ckpt = torch.load(tmp_path / "model.pt", weights_only=True)
    assert ckpt["global_step"] == 64 + 128 and (tmp_path / "curves.png").exists()
    assert not [p for p in os.listdir(tmp_path) if ".tmp" in p]


@pytest.fixture
def stop_signals_default():
    """SIGTERM and SIGHUP as a terminal's process has them, even if pytest runs under nohup."""
    previous = {s: signal.signal(s, signal.SIG_DFL) for s in (signal.SIGTERM, signal.SIGHUP)}
    yield
    for s, handler in previous.items():
        signal.signal(s, handler)


def test_a_run_under_nohup_leaves_sighup_ignored_and_every_handler_as_it_found_it():
    previous = signal.signal(signal.SIGHUP, signal.SIG_IGN)   # what nohup hands a process
    try:
        before = {s: signal.getsignal(s) for s in agv.STOP_SIGNALS}
        with agv.deferred_signals({"now": 0, "saving": False}):
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN   # the user asked so
            assert signal.getsignal(signal.SIGINT) is not before[signal.SIGINT]   # caught
        assert {s: signal.getsignal(s) for s in agv.STOP_SIGNALS} == before
    finally:
        signal.signal(signal.SIGHUP, previous)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_save_the_run_and_exit_with_128_plus_the_signal(
        signum, tmp_path, monkeypatch, capsys, stop_signals_default):
    real_train = agv.train

    def signal_after_two_iterations(*args):
        for k, record in enumerate(real_train(*args)):
            if k == 1:
                os.kill(os.getpid(), signum)
            yield record
    monkeypatch.setattr(agv, "train", signal_after_two_iterations)
    assert agv.main(["--out", str(tmp_path), "--quiet", "--total-timesteps", "100000",
                     *[f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]]) == 128 + signum
    assert torch.load(tmp_path / "model.pt", weights_only=True)["global_step"] == 64 + 2 * 128
    assert "continue with" in capsys.readouterr().err


def test_a_checkpoint_resumes_only_into_its_own_run(finished_run, tmp_path, capsys):
    other = tmp_path / "other"
    agv.run(tiny_config(other, scene="simple_dynamic", algo="ppo", seed=3), quiet=True)
    mine = copy_run(finished_run, tmp_path / "mine")
    before = files_of(mine)
    (mine / "model.pt").write_bytes((other / "model.pt").read_bytes())   # cp A/model.pt B/
    assert agv.main(["--resume", str(mine / "model.pt"), "--total-timesteps", "5000"]) == 1
    assert "is not the run of" in (err := one_error_line(capsys)) and "algo" in err
    assert files_of(mine) == {**before, "model.pt": (other / "model.pt").read_bytes()}
    same = copy_run(finished_run, tmp_path / "same")   # same settings, but a step never logged
    ckpt = torch.load(same / "model.pt", weights_only=True)
    torch.save({**ckpt, "global_step": ckpt["global_step"] - 5}, same / "model.pt")
    assert agv.main(["--resume", str(same / "model.pt"), "--total-timesteps", "5000"]) == 1
    assert "never logged" in one_error_line(capsys)


def test_a_damaged_metrics_csv_is_named_and_overwrite_still_starts_again(finished_run, tmp_path,
                                                                         capsys):
    run = copy_run(finished_run, tmp_path / "run")
    argv = ["--out", str(run), "--quiet", "--total-timesteps", str(64 + 128),
            *[f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]]
    for damage in (b"", b"global_step,wall_s\n1,x\n", bytes(range(256))):
        (run / "metrics.csv").write_bytes(damage)
        assert agv.main(argv) == 1
        assert "metrics.csv is damaged" in one_error_line(capsys)
    assert agv.main(argv + ["--overwrite"]) == 0
    capsys.readouterr()
    (run / "metrics.csv").unlink()
    (run / "metrics.csv").mkdir()   # not a file: refused before config.json is written again
    config = (run / "config.json").read_bytes()
    assert agv.main(argv + ["--overwrite"]) == 1
    assert "is not a file" in one_error_line(capsys)
    assert (run / "config.json").read_bytes() == config


@pytest.mark.parametrize("bad", [dict(scene=[1, 2]), dict(config=3), dict(global_step="5"),
                                 dict(global_step=-5000), dict(torch_rng=[1, 2]),
                                 dict(rng={"state": 1}), dict(episodes=[[1, 2]])])
def test_a_checkpoint_s_values_are_checked_not_only_its_keys(bad, finished_run, tmp_path, capsys):
    ckpt = torch.load(finished_run / "model.pt", weights_only=True)
    torch.save({**ckpt, **bad}, tmp_path / "model.pt")
    for action in (["--eval", str(tmp_path / "model.pt")],
                   ["--resume", str(tmp_path / "model.pt"), "--total-timesteps", "5000"]):
        assert agv.main(action) == 1
        assert str(tmp_path / "model.pt") in one_error_line(capsys)
    assert os.listdir(tmp_path) == ["model.pt"]


def test_a_model_trained_on_a_gpu_evaluates_and_resumes_on_a_cpu(finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    ckpt = torch.load(run / "model.pt", weights_only=True)
    torch.save({**ckpt, "config": {**ckpt["config"], "device": "cuda"}}, run / "model.pt")
    assert agv.evaluate(str(run / "model.pt"), episodes=2)["success"].shape == (2,)
    assert agv.main(["--resume", str(run / "model.pt"), "--total-timesteps",
                     str(ckpt["global_step"] + 128), "--quiet"]) == 0


def test_resuming_through_a_symlink_keeps_the_link(finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    (run / "model.pt").rename(run / "real.pt")
    (run / "model.pt").symlink_to("real.pt")
    step = torch.load(run / "real.pt", weights_only=True)["global_step"]
    assert agv.main(["--resume", str(run / "model.pt"), "--total-timesteps", str(step + 128),
                     "--quiet"]) == 0
    assert (run / "model.pt").is_symlink()
    assert torch.load(run / "real.pt", weights_only=True)["global_step"] == step + 128


real_record = agv.record_episodes


def test_ctrl_c_during_the_gif_leaves_no_temporary_file(finished_run, tmp_path, monkeypatch):
    from matplotlib.animation import PillowWriter
    run, frames, real_grab = copy_run(finished_run, tmp_path / "run"), [], PillowWriter.grab_frame

    def ctrl_c_at_the_third_frame(self, **kw):
        frames.append(1)
        if len(frames) == 3:
            raise KeyboardInterrupt
        real_grab(self, **kw)
    monkeypatch.setattr(PillowWriter, "grab_frame", ctrl_c_at_the_third_frame)
    def ten_steps(*args):   # the first ten steps of the episode are enough to draw
        cfg, scene, recorded = real_record(*args)
        return cfg, scene, [recorded[0][:10]]
    monkeypatch.setattr(agv, "record_episodes", ten_steps)
    assert agv.main(["--eval", str(run / "model.pt"), "--gif"]) == 130
    assert not [p for p in os.listdir(run) if "tmp" in p or p == "episode.gif"]


def test_a_run_counts_as_done_only_when_its_model_is_at_the_end(finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    cfg = agv.Config(**{**agv.read_json(run / "config.json"), "out": str(run)})
    (run / "config.json").write_text(agv.json.dumps(dataclasses.asdict(cfg)))
    assert agv.run_status(cfg) == "done"
    rate = agv.evaluation(str(run), episodes=2)
    assert agv.read_json(run / "eval.json") == dict(success_rate=rate, global_step=64 + 8 * 128,
                                                    episodes=2)
    # the last metrics row is at the end, but model.pt is not: the final save never happened
    (run / "model.pt").write_bytes((run / "model_50pct.pt").read_bytes())
    assert agv.run_status(cfg) == "partial"
    agv.evaluation(str(run), episodes=2)   # rates the model that is there now
    assert agv.read_json(run / "eval.json")["global_step"] == 64 + 4 * 128


def study_command(tmp_path, total):
    sizes = {**TINY, "num_envs": 16, "num_steps": 16, "batch_size": 256}   # 3x TINY's steps/s
    return subprocess.Popen(
        [sys.executable, os.path.abspath(agv.__file__), "--compare", "--scene", "simple_static",
         "--seeds", "1", "--total-timesteps", str(total),
         *[f"--{k.replace('_', '-')}={v}" for k, v in sizes.items()]],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def worker_pids(tmp_path, study):
    """The pids in the study's run.lock files, once both runs are training."""
    deadline, pids = time.time() + 60, []
    while len(pids) < 2 and time.time() < deadline:   # the two workers' pids, once each
        locks = list(tmp_path.glob("runs/*/run.lock"))
        pids = sorted({int(p.read_text()) for p in locks if p.read_text().strip().isdigit()})
        time.sleep(0.2)
    assert len(pids) == 2 and study.pid not in pids, pids
    return pids


def alive_after(pids, seconds):
    """Those of `pids` still running (not zombies) after waiting up to `seconds` for them."""
    def running(p):
        with contextlib.suppress(OSError):
            return "Z" not in open(f"/proc/{p}/stat").read().split()[2]
        return False
    deadline = time.time() + seconds
    while any(map(running, pids)) and time.time() < deadline:
        time.sleep(0.2)
    return [p for p in pids if running(p)]


@slow
def test_a_study_names_a_run_it_did_not_finish_and_ends_with_its_workers(tmp_path):
    study = study_command(tmp_path, 30_000)   # a worker interrupted: no table, exit 1
    os.kill(worker_pids(tmp_path, study)[0], signal.SIGINT)
    output, _ = study.communicate(timeout=120)
    assert study.returncode == 1 and "did not finish" in output and "| scene |" not in output
    study = study_command(tmp_path, 30_000)   # kill -9 the study: its workers end with it
    pids = worker_pids(tmp_path, study)
    study.kill()
    study.wait()
    assert not alive_after(pids, 30), "the workers outlived their study"
    study = study_command(tmp_path, 30_000)   # the same command goes on, each step once
    output, _ = study.communicate(timeout=300)
    assert study.returncode == 0 and "| simple_static | ppo |" in output, output
    for algo in agv.ALGOS:
        steps = [r["global_step"] for r in agv.read_metrics(
            next(tmp_path.glob(f"runs/simple_static__{algo}__s1__*/metrics.csv")))]
        assert steps == sorted(set(steps)) and steps[-1] >= 30_000


@slow
def test_a_study_killed_during_a_run_s_final_save_leaves_no_worker_and_starts_no_next_run(
        tmp_path):
    total = 8192
    study = study_command(tmp_path, total)   # three runs, two workers: one run waits
    pids, deadline = worker_pids(tmp_path, study), time.time() + 120
    while time.time() < deadline and not any(   # a run's last row is logged: its save begins
            (rows := rows_of(m)) and rows[-1]["global_step"] >= total
            for m in tmp_path.glob("runs/*/metrics.csv")):
        time.sleep(0.02)
    study.kill()   # kill -9: no handler, the workers are told only by the kernel or their watch
    study.wait()
    assert not alive_after(pids, 10), "a worker outlived its study"
    assert len(list(tmp_path.glob("runs/*/metrics.csv"))) == 2   # the queued run never began
    for model in tmp_path.glob("runs/*/model.pt"):   # what was saved is whole
        assert torch.load(model, weights_only=True)["global_step"] in [
            r["global_step"] for r in rows_of(model.parent / "metrics.csv")]


@pytest.mark.parametrize("argv, message", [
    (["--compare", "--seeds", "0"], "--seeds must lie in 1..1000"),
    (["--compare", "--seeds", "100000000"], "--seeds must lie in 1..1000"),
    (["--eval", "x/model.pt", "--episodes", "0"], "--episodes must lie in 1..10,000"),
    (["--eval", "x/model.pt", "--episodes", "1000000"], "--episodes must lie in 1..10,000"),
    (["--eval", "x/model.pt", "--gif", "--episodes", "0"], "--episodes must lie in 1..20"),
    (["--eval", ""], "--eval needs the path of a model.pt"),
    (["--resume", ""], "--resume needs the path of a model.pt"),
    (["--compare", "--scene", "warehouse"], "valid scenes: simple_static"),
    (["--compare", "--out", "x"], "drop --out"),
    (["--resume", "x/model.pt", "--beta", "2"], "drop ['beta']"),
])
def test_cli_refuses_bad_study_and_resume_requests(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        agv.main(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


# --- Nothing lost, round three: each case of the hostile probe, and the rules behind them ---

TINY_FLAGS = [f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]


def rows_of(path):
    return agv.read_metrics(path)


@slow
def test_a_dropped_terminal_saves_the_run_and_exits_129(tmp_path):
    import pty
    master, slave = pty.openpty()
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, agv.__file__, "--total-timesteps", "5000000",
                             "--out", str(out), *TINY_FLAGS], stdin=slave, stdout=slave,
                            stderr=slave, start_new_session=True,   # even under nohup:
                            preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_DFL))
    os.close(slave)
    deadline = time.time() + 60
    while len(rows_of(out / "metrics.csv")) < 4 and time.time() < deadline:
        os.read(master, 65536) if os.path.exists(out) else None
        time.sleep(0.1)
    os.close(master)   # the terminal goes: every write to it now fails with EIO
    time.sleep(1.0)    # it goes on printing progress lines into the dead terminal
    proc.send_signal(signal.SIGHUP)   # what a dropped session's processes receive
    assert proc.wait(60) == 128 + signal.SIGHUP
    step = torch.load(out / "model.pt", weights_only=True)["global_step"]
    assert step == rows_of(out / "metrics.csv")[-1]["global_step"] > 0
    assert (out / "curves.png").exists()


def test_a_linked_model_pt_resumes_its_own_run_and_never_writes_another_s(finished_run,
                                                                         tmp_path):
    a, b = copy_run(finished_run, tmp_path / "A"), copy_run(finished_run, tmp_path / "B")
    (b / "model.pt").unlink()
    (b / "model.pt").symlink_to(a / "model.pt")   # B's model.pt is A's
    own = lambda: {k: v for k, v in files_of(b).items() if k != "model.pt"}   # A's, linked
    before = own()
    step = torch.load(a / "model.pt", weights_only=True)["global_step"]
    assert agv.main(["--resume", str(b / "model.pt"), "--total-timesteps", str(step + 128),
                     "--quiet"]) == 0
    assert own() == before and (b / "model.pt").is_symlink()   # B is as it was
    assert rows_of(a / "metrics.csv")[-1]["global_step"] == step + 128   # A went on, in A
    assert agv.main(["--resume", str(a / "model.pt"), "--total-timesteps", str(step + 256),
                     "--quiet"]) == 0   # and A's own run is still its own


def test_a_checkpoint_is_read_under_the_lock_so_a_second_resume_never_cuts_the_first_back(
        finished_run, tmp_path, monkeypatch):
    run = copy_run(finished_run, tmp_path / "run")
    model, real_take = str(run / "model.pt"), agv.RunFiles.take_lock
    step = torch.load(model, weights_only=True)["global_step"]
    cfg = agv.Config(**torch.load(model, weights_only=True)["config"])
    other = []

    def slow_lock(self):   # between our first read and our lock, another resume runs
        if not other:
            other.append("runs")
            agv.run(dataclasses.replace(cfg, total_timesteps=step + 256, out=""), resume=model,
                    quiet=True)
        real_take(self)
    monkeypatch.setattr(agv.RunFiles, "take_lock", slow_lock)
    with pytest.raises(agv.RunError, match="at or past total_timesteps"):
        agv.run(dataclasses.replace(cfg, total_timesteps=step + 128, out=""), resume=model,
                quiet=True)
    steps = [r["global_step"] for r in rows_of(run / "metrics.csv")]
    assert steps[-1] == step + 256 and steps == sorted(set(steps))   # nothing cut back


@slow   # one_study trains a study
def test_the_study_refuses_a_folder_that_is_not_its_run_before_training_anything(
        tmp_path, monkeypatch, one_study):
    cfg, runs = study_folders(tmp_path, monkeypatch, one_study)
    (runs["rnd_ppo"] / "model.pt").write_bytes((runs["ppo"] / "model.pt").read_bytes())
    config = json.loads((runs["rnd_ppo_count"] / "config.json").read_text())
    (runs["rnd_ppo_count"] / "config.json").write_text(json.dumps({**config, "beta": 3.0}))
    (runs["ppo"] / "metrics.csv").unlink()
    with pytest.raises(agv.RunError) as e:
        agv.compare(cfg, ["simple_static"], seeds=2, jobs=2)
    text = str(e.value)
    assert "cannot count 3 run folders" in text and "--resume" not in text
    assert f"{runs['rnd_ppo']}" in text and "differ in algo" in text   # a foreign model.pt
    assert "beta 3.0, not 2.0" in text                                  # edited settings
    assert f"{runs['ppo']} has a model.pt but no metrics.csv" in text   # a file gone
    assert not list(tmp_path.glob("runs/*__s2*"))   # nothing trained meanwhile


@slow   # one_study trains a study
def test_a_run_of_before_the_arms_is_never_counted_under_the_paper_s_arm(tmp_path, monkeypatch,
                                                                         one_study):
    cfg, runs = study_folders(tmp_path, monkeypatch, one_study)
    config = json.loads((runs["rnd_ppo"] / "config.json").read_text())
    (runs["rnd_ppo"] / "config.json").write_text(json.dumps({**config, "episodic_cell": 2.0}))
    assert "episodic_cell 2.0, not 0.0" in agv.run_status(dataclasses.replace(
        agv.for_algo(cfg, "rnd_ppo"), seed=1, out=str(runs["rnd_ppo"])))


@slow   # one_study trains a study
def test_a_bad_eval_json_is_refused_in_one_line_naming_the_file(tmp_path, monkeypatch, one_study):
    cfg, runs = study_folders(tmp_path, monkeypatch, one_study)
    path = runs["ppo"] / "eval.json"
    good = json.loads(path.read_text())
    for bad in ("high", 5.0, -0.1, True):
        path.write_text(json.dumps({**good, "success_rate": bad}))
        with pytest.raises(agv.RunError, match=r"eval.json: success_rate must be a number in "
                                                r"\[0, 1\]"):
            agv.evaluation(str(runs["ppo"]))


def study_stops_at(tmp_path, signals):
    study = study_command(tmp_path, 5_000_000)
    pids = worker_pids(tmp_path, study)
    start = time.time()
    for k, signum in enumerate(signals):
        if k:
            time.sleep(2.5)
        study.send_signal(signum)   # to the study's own process only (kill -INT)
    output, _ = study.communicate(timeout=60)
    took = time.time() - start - 2.5 * (len(signals) - 1)
    assert not alive_after(pids, 10), "the workers outlived their study"
    for model in tmp_path.glob("runs/*/model.pt"):   # each run saved what it had finished
        steps = rows_of(model.parent / "metrics.csv")
        assert torch.load(model, weights_only=True)["global_step"] == steps[-1]["global_step"]
    return study.returncode, took, output


@slow
def test_a_signal_to_the_study_alone_stops_all_of_it_saving_within_ten_seconds(tmp_path):
    code, took, output = study_stops_at(tmp_path, [signal.SIGINT])
    assert code == 130 and took < agv.STUDY_GRACE + 5 and "| scene |" not in output


@slow
def test_the_study_passes_a_sigterm_on_to_its_runs_as_sigterm(tmp_path):
    code, took, output = study_stops_at(tmp_path, [signal.SIGTERM])   # a scheduler's stop
    assert code == 128 + signal.SIGTERM and took < agv.STUDY_GRACE + 5
    assert "SIGTERM: finishing" in output and "SIGINT" not in output   # the workers were told


@slow   # one_study trains a study
def test_a_sigterm_during_the_study_s_final_table_ends_it_in_one_line(
        tmp_path, monkeypatch, capsys, one_study, stop_signals_default):
    cfg, runs = study_folders(tmp_path, monkeypatch, one_study)   # every run done: no training
    (tmp_path / "README.md").write_text("<!-- results:start -->\nold\n<!-- results:end -->\n")
    signal.signal(signal.SIGTERM, agv._stopped_while_starting)   # what the script installs
    real = agv.results_markdown

    def signalled(table):   # the signal arrives while the table is being made
        os.kill(os.getpid(), signal.SIGTERM)
        return real(table)
    monkeypatch.setattr(agv, "results_markdown", signalled)
    argv = ["--compare", "--scene", "simple_static", "--seeds", "1", "--total-timesteps",
            str(cfg.total_timesteps), *[f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]]
    assert agv.main(argv) == 128 + signal.SIGTERM
    assert capsys.readouterr().err == "interrupted: SIGTERM, while no run was training\n"
    assert "old" in (tmp_path / "README.md").read_text()   # nothing half-written


@slow
def test_a_second_signal_to_the_study_ends_it_too(tmp_path):
    code, took, output = study_stops_at(tmp_path, [signal.SIGINT, signal.SIGINT])
    assert code == 130 and took < agv.STUDY_GRACE + 5


@slow
def test_a_signal_while_the_interpreter_exits_after_a_saved_stop_changes_nothing(tmp_path):
    """Once main() has returned all is saved: a Ctrl-C during the exit (here held 2 s open, as
    joining a study's threads may) neither prints a traceback nor turns 130 into -2."""
    prelude = ("import sys, time, threading, runpy; threading._register_atexit(time.sleep, 2); "
               "sys.argv = ['rnd_ppo_agv.py'] + sys.argv[1:]; "
               f"runpy.run_path({agv.__file__!r}, run_name='__main__')")
    run = subprocess.Popen([sys.executable, "-c", prelude, "--total-timesteps", "5000000",
                            "--out", str(tmp_path), "--quiet", *TINY_FLAGS],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 60
    while len(rows_of(tmp_path / "metrics.csv")) < 2 and time.time() < deadline:
        time.sleep(0.1)
    run.send_signal(signal.SIGINT)   # the run saves, main() returns 130, the exit begins
    while not (tmp_path / "curves.png").exists() and time.time() < deadline:
        time.sleep(0.1)   # the last thing the save writes
    time.sleep(0.5)
    run.send_signal(signal.SIGINT)   # within the 2 s of the exit
    output, _ = run.communicate(timeout=60)
    assert run.returncode == 130 and "interrupted:" in output
    assert "Traceback" not in output and "KeyboardInterrupt" not in output, output


@pytest.mark.parametrize("argv, message", [
    (["--hidden", "1000000000"], "would need about"),
    (["--rnd-k", "1000000000"], "would need about"),
    (["--rnd-hidden", "1000000000"], "would need about"),
    (["--num-steps", "1000000000"], "would need about"),
    (["--num-envs", "100000000"], "would need about"),
    (["--torch-threads", "100000000"], "torch_threads must lie in [1, 1024]"),
    (["--lr", "1e300"], "lr must fit a float32"),
    (["--clip-eps", "1e308"], "clip_eps must fit a float32"),
    (["--ent-coef", "1e-45"], "ent_coef must fit a float32"),
])
def test_sizes_and_floats_out_of_range_are_refused_before_anything_is_built(
        argv, message, capsys, tmp_path, monkeypatch):
    built = []
    monkeypatch.setattr(agv, "AGVArena", lambda *a, **k: built.append(1))
    with pytest.raises(SystemExit) as e:
        agv.main(argv + ["--out", str(tmp_path / "run")])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not built and not (tmp_path / "run").exists()


@pytest.mark.parametrize("damage, message", [
    (lambda c: c["config"].update(hidden=10 ** 12), "would need about"),
    (lambda c: c["scene"].update(max_steps=10 ** 15), "max_steps at most 100,000"),
    (lambda c: c["agent"][next(iter(c["agent"]))].fill_(float("nan")), "NaN, inf or no tensor"),
])
def test_a_model_pt_with_impossible_numbers_is_refused_in_one_line(damage, message,
                                                                   finished_run, tmp_path,
                                                                   capsys):
    run = copy_run(finished_run, tmp_path / "run")
    ckpt = torch.load(run / "model.pt", weights_only=True)
    damage(ckpt)
    torch.save(ckpt, run / "model.pt")
    for action in (["--eval", str(run / "model.pt"), "--episodes", "1"],
                   ["--resume", str(run / "model.pt"), "--total-timesteps", "100000"]):
        assert agv.main(action) == 1
        line = one_error_line(capsys)
        assert message in line and str(run / "model.pt") in line


def test_a_full_disk_mid_row_names_metrics_csv_first_and_leaves_no_half_row(tmp_path,
                                                                           monkeypatch):
    real_open, real_atomic, calls = open, agv.write_atomic, []

    class HalfWrite:
        def __init__(self, f):
            self.f = f

        def __getattr__(self, name):
            return getattr(self.f, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return self.f.__exit__(*exc)

        def write(self, text):   # the disk fills up halfway through the row
            self.f.write(text[:len(text) // 2])
            self.f.flush()
            raise OSError(agv.errno.ENOSPC, "No space left on device")

    def full_at_the_second_row(path, mode="r", *args, **kw):
        f = real_open(path, mode, *args, **kw)
        if str(path).endswith("metrics.csv") and mode.startswith("a"):
            calls.append(1)
            if len(calls) == 2:
                return HalfWrite(f)
        return f

    def disk_full(path, write):
        if calls[1:] and path.endswith("model.pt"):
            raise agv.RunError(f"cannot write {path}: no space left on the device")
        return real_atomic(path, write)
    monkeypatch.setattr(agv, "open", full_at_the_second_row, raising=False)
    monkeypatch.setattr(agv, "write_atomic", disk_full)
    with pytest.raises(agv.RunError) as e:
        agv.run(tiny_config(tmp_path, total_timesteps=64 + 4 * 128), quiet=True)
    assert str(e.value).startswith(f"cannot write {tmp_path / 'metrics.csv'}: no space left")
    assert "then cannot write" in str(e.value) and "model.pt" in str(e.value)
    text = (tmp_path / "metrics.csv").read_text()
    assert text.endswith("\n") and len(rows_of(tmp_path / "metrics.csv")) == 1


def test_how_to_continue_quotes_a_path_that_holds_a_space(tmp_path):
    out = agv.run(tiny_config(tmp_path / "my runs" / "a b", total_timesteps=64 + 128),
                  quiet=True)
    files = agv.RunFiles(agv.Config(out=out), True)
    files.last_good = {"global_step": 192}
    line = files.how_to_continue()
    assert line.endswith(f"--resume '{os.path.join(out, 'model.pt')}'")


@slow
def test_the_file_imports_and_runs_where_there_is_no_fcntl_and_no_sighup(tmp_path):
    """Windows has neither: the file must import, print --help and train there."""
    prelude = ("import sys, signal, runpy; sys.modules['fcntl'] = None; del signal.SIGHUP; "
               "sys.argv = ['rnd_ppo_agv.py'] + sys.argv[1:]; "
               f"runpy.run_path({agv.__file__!r}, run_name='__main__')")
    for argv in (["--help"], ["--total-timesteps", "320", "--out", str(tmp_path / "r"),
                              "--quiet", *TINY_FLAGS]):
        done = subprocess.run([sys.executable, "-c", prelude, *argv], capture_output=True,
                              text=True, timeout=120)
        assert done.returncode == 0, done.stderr
    assert "no file lock on this platform" in done.stderr
    assert rows_of(tmp_path / "r" / "metrics.csv")[-1]["global_step"] == 320


@slow   # one_study trains a study
def test_a_study_run_resumed_by_hand_stays_the_study_s(tmp_path, monkeypatch, one_study):
    # --resume writes the run's real, absolute directory into config.json (and may change the
    # device and threads): the study still counts the run as its own
    cfg, runs = study_folders(tmp_path, monkeypatch, one_study)
    path = runs["ppo"] / "config.json"
    config = json.loads(path.read_text())
    path.write_text(json.dumps({**config, "out": str(tmp_path / runs["ppo"]), "torch_threads": 2}))
    study_cfg = dataclasses.replace(agv.for_algo(cfg, "ppo"), seed=1, out=str(runs["ppo"]))
    assert agv.run_status(study_cfg) == "done"
