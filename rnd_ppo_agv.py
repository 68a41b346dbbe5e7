"""RND-PPO for AGV path planning: a single-file reference implementation.

Re-creates "Random Network Distillation Based Deep Reinforcement Learning for AGV Path
Planning" (Yin, Su, Lin, Zhen, Festl, Watzenig; arXiv 2404.12594). The paper used Unity and
ML-Agents; this file replaces them with pymunk (2-D physics), numpy (ray sensors) and torch.

Read from the top to the end of train(); each part is the paper's, in its order:
  Config          every setting of a run, each also a command-line flag
  Section II      the arena: Scene and SCENES, cast_rays, AGVArena (Eq. 2's reward r_e, the
                  76-float observation)
  Section III     RunningMeanStd and RewardNormaliser, ActorCritic (pi_theta, V), RND (f, f_hat,
                  Eq. 3's r_i), gae (Eq. 4 generalised), ppo_loss (Eqs. 5-6), total_loss
  Algorithm 1     collect (line 5), train_predictor (lines 7-12), ppo_update (lines 17-20) and
                  train(): lines 1-21 of the pseudocode, each block marked "Line k"
What follows train() serves other purposes, each part pointed to where it is used:
  Beyond the paper  EpisodicCount, r_i's episodic count (--algo rnd_ppo_count)
  Speed           numpy_actor, line 5's policy mean in numpy
  Input checks    validate(), the scene checks and the flood fill that finds unreachable targets
  Run files       run(): config.json, metrics.csv, model.pt, resume, signals, the progress line
  Evaluation and figures, the study (--compare), --benchmark, --explain, the command line

Run:  python rnd_ppo_agv.py --scene simple_static      (trains RND-PPO; --algo ppo: baseline)"""
from __future__ import annotations

import argparse
import collections
import contextlib
import cProfile
import dataclasses
import errno
import fnmatch
import functools
import glob
import io
import json
import math
import multiprocessing
import os
import pstats
import shlex
import signal
import sys
import tempfile
import threading
import time
import warnings
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

try:   # the run directory's lock (RunFiles.take_lock): fcntl on POSIX; elsewhere none
    import fcntl
except ImportError:
    fcntl = None


def _stopped_while_starting(signum, frame):   # nothing has started: nothing to save
    if "Interrupted" in globals():   # main() is on: it says so and exits 128 + signum
        raise Interrupted(f"{signal.Signals(signum).name}, while no run was training", signum)
    sys.stderr.write(f"{signal.Signals(signum).name} while starting: nothing was run\n")
    os._exit(128 + signum)   # at once: an exception inside an import can be wrapped in another


if __name__ in ("__main__", "__mp_main__"):   # as a script or a study's worker, not imported
    for _s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP")):   # torch loads
        if _s is not None and signal.getsignal(_s) is not signal.SIG_IGN:   # nohup's stays
            signal.signal(_s, _stopped_while_starting)

import numpy as np
import pymunk
import pymunk.batch
import torch
from torch import nn


# =============================================================================================
# Config
# =============================================================================================

COMMON = "common settings"
HYPER = "Algorithm 1's hyper-parameters (the paper gives no values)"
DIFFER = "where we differ from Algorithm 1 (README: What differs from the paper)"
RESEARCH = "research switches (beyond the paper)"
# The arms: the PPO baseline, the paper's RND-PPO, and RND-PPO with NGU's episodic count on r_i
ALGOS = ("ppo", "rnd_ppo", "rnd_ppo_count")
RND_ALGOS = ("rnd_ppo", "rnd_ppo_count")   # the arms with a curiosity (beta, f_hat, r_i)
ALGO_LABELS = {"ppo": "PPO", "rnd_ppo": "RND-PPO",
               "rnd_ppo_count": "RND-PPO + episodic count (beyond the paper)"}
# Each arm's own settings (figures/research.md: the tuning rounds), filled in by Config if not given
ALGO_DEFAULTS = {"gamma": {"ppo": 0.999, "rnd_ppo": 0.999, "rnd_ppo_count": 0.999},
                 "std_max": {"ppo": 0.0, "rnd_ppo": 1.0, "rnd_ppo_count": 1.0},
                 "episodic_cell": {"ppo": 0.0, "rnd_ppo": 0.0, "rnd_ppo_count": 2.0}}


def _setting(default, help, group=HYPER):
    return dataclasses.field(default=default, metadata={"help": help, "group": group})


@dataclasses.dataclass
class Config:
    """Every setting of a run. Each field is also a command-line flag (num_envs -> --num-envs).
    gamma, std_max and episodic_cell, when not given, are the arm's own (ALGO_DEFAULTS); build
    a new Config to change the arm, since dataclasses.replace keeps the filled-in values."""
    scene: str = _setting("simple_static", "warehouse layout, a name in SCENES (start, targets, "
                          "MaxStep, reward and sensors: the paper's; shelves: ours)", COMMON)
    algo: str = _setting("rnd_ppo", "rnd_ppo: the paper's RND-PPO; ppo: the baseline, the same "
                         "loop without r_i (beta 0, f_hat untrained) with one value head (it "
                         "has one reward) and no std cap (its best in tuning on the paper's "
                         "four scenes: figures/research.md); rnd_ppo_count: RND-PPO with "
                         "r_i divided by an episodic count (beyond the paper)", COMMON)
    seed: int = _setting(1, "seeds torch, numpy and the arena", COMMON)
    total_timesteps: int = _setting(300_000, "training length in decisions, summed over envs "
                                    "(the paper's budget: 1M)", COMMON)
    out: str = _setting("", "run directory", COMMON)
    device: str = _setting("auto", "auto, cpu or cuda", COMMON)
    torch_threads: int = _setting(1, "torch CPU threads (small MLPs run fastest on 1)", COMMON)
    num_envs: int = _setting(16, "arena copies stepped together (not in the paper; "
                             "ML-Agents' buffer_size: 10240 decisions per update)")
    num_steps: int = _setting(64, "T, decisions per env per iteration, the paper's N: T_m "
                              "holds num_envs x T (ML-Agents' time_horizon: 64)")
    alpha: float = _setting(1.0, "alpha, the weight of r_e_hat on line 15 (not in the paper; "
                            "ML-Agents' extrinsic strength: 1)")
    beta: float = _setting(2.0, "beta, the weight of r_i_hat on line 15 (not in the paper; "
                           "ML-Agents' RND strength: 1.0 by default, 0.01 in its PyramidsRND "
                           "example, on r_i not normalised)")
    n_pre: int = _setting(4, "N_pre, predictor steps per iteration, lines 7-12 (not in the "
                          "paper; ML-Agents: one on each PPO minibatch, 3 x 10 per update)")
    epochs: int = _setting(3, "E, PPO epochs over T_m per iteration, line 17 (not in the "
                           "paper; ML-Agents' default: 3)")
    batch_size: int = _setting(256, "B, the minibatch of PPO and the predictor (not in the "
                               "paper; ML-Agents' default: 1024, a last short one dropped)")
    clip_eps: float = _setting(0.2, "epsilon of Eq. (6) (not in the paper; ML-Agents' "
                               "default: 0.2, decayed to 0.1, and it clips the value loss too)")
    gamma: float = _setting(None, "discount of r_e, or of r with one value head (not in the "
                            "paper; ML-Agents' default: 0.99)")
    gamma_i: float = _setting(0.99, "discount of r_i, line 13 and r_i's value head (not in the "
                              "paper; ML-Agents' RND default: 0.99)")
    gae_lambda: float = _setting(0.95, "GAE lambda; Eq. (4) is lambda = 1 (not in the paper; "
                                 "ML-Agents' default: 0.95)")
    lr: float = _setting(3e-4, "Adam step size of policy and critic, line 19 (not in the "
                         "paper; ML-Agents' default: 3e-4)")
    rnd_lr: float = _setting(1e-3, "Adam step size of the predictor f_hat, line 11 (not in "
                             "the paper; ML-Agents' RND default: 1e-4)")
    ent_coef: float = _setting(0.01, "weight of the entropy bonus on line 19 (not in the paper; "
                               "ML-Agents' beta: 5e-3, decayed to 1e-5)")
    vf_coef: float = _setting(0.5, "weight of half the critic's squared error, summed over the "
                              "value heads, on line 19 (not in the paper; ML-Agents: 0.5 x the "
                              "heads' mean of the clipped error, the same with 2 heads)")
    max_grad_norm: float = _setting(0.5, "gradient norm clip of each PPO step (not in the "
                                    "paper; ML-Agents clips none: 1e9 for its way)")
    hidden: int = _setting(128, "units per hidden layer of policy and critic (not in the "
                           "paper; ML-Agents' default: 128)")
    layers: int = _setting(2, "hidden layers of policy and critic (not in the paper; "
                           "ML-Agents' default: 2)")
    rnd_hidden: int = _setting(64, "units of f's and f_hat's 2 hidden layers, 76 -> 64 -> 64 "
                               "-> k (not in the paper; ML-Agents' RND: network_settings' 2 "
                               "Swish layers, 76 -> 128 -> 128, the last one f; PyramidsRND: "
                               "64 x 3)")
    rnd_k: int = _setting(64, "k, the output size of f and f_hat, Eq. (3) (not in the paper; "
                          "ML-Agents' RND: its last layer's units, 128 by default)")
    decision_period: int = _setting(5, "physics steps of 0.02 s per decision, the action held "
                                    "(not in the paper; ML-Agents' DecisionRequester "
                                    "default: 5)", DIFFER)
    warmup_steps: int = _setting(2048, "random decisions that warm up the observation "
                                 "normaliser (RND's recipe; not in the paper)", DIFFER)
    value_heads: int = _setting(2, "2: a value head per reward (ML-Agents' way); 1: one critic "
                                "on r (the paper's text); ppo has 1", DIFFER)
    std_max: float = _setting(None, "cap on the policy's std, 0: none (the paper's); a clamp: "
                              "a std pushed above it stays at it", DIFFER)
    bound_coef: float = _setting(0.5, "weight of a penalty on the policy's mean outside "
                                 "[-1, 1]; 0: none (the paper's)", DIFFER)
    r_i_window: int = _setting(10240, "line 13's statistics over about this many returns; "
                               "0: all (RND's recipe)", DIFFER)
    norm_r_e: bool = _setting(False, "normalise r_e as line 14 does (the paper's); off: r_e as "
                              "Eq. (2) gives it (ML-Agents' way)", DIFFER)
    adv_norm: str = _setting("off", "off: the advantages as line 16 gives them (the paper's); "
                             "minibatch: normalised in each minibatch (the PPO implementation "
                             "details); ml-agents: two heads' advantages averaged, not summed, "
                             "then normalised once over T_m (ML-Agents' way)", DIFFER)
    lr_decay: str = _setting("off", "off: constant (ours); lr: the step size falls linearly to "
                             "0; ml-agents: also epsilon to 0.1 and the entropy weight to 1e-5, "
                             "ML-Agents' default schedules", DIFFER)
    episodic_cell: float = _setting(None, "side (m) of the cells of r_i's episodic count: r_i "
                                    "/ sqrt(decisions in the cell this episode); 0: off "
                                    "(rnd_ppo_count: 2)", RESEARCH)
    rnd_input: str = _setting("all", "what f and f_hat see: all (the paper's), or position",
                              RESEARCH)
    rnd_target_scale: float = _setting(1.0, "weight of the target's x, z in what f and f_hat "
                                       "see: above 1, novel means new with this target",
                                       RESEARCH)
    target_obs: str = _setting("world", "obs 3:6, the target: world (the paper's), or agent: "
                               "its x, z relative to the AGV's", RESEARCH)

    def __post_init__(self):
        for name, mode in OLD_MODES.items():   # a setting that was on or off before its modes
            if isinstance(getattr(self, name), bool):
                setattr(self, name, mode[getattr(self, name)])
        for name, own in ALGO_DEFAULTS.items():
            if getattr(self, name) is None:
                setattr(self, name, own.get(self.algo, own["rnd_ppo"]))

# =============================================================================================
# Section II -- the AGV path-planning arena
# =============================================================================================
# The paper's scenes live in Unity's X-Z plane at height Y = 0.5. Here the plane is pymunk's
# 2-D plane: a position (x, z) in metres, the arena centred on the origin.

AGV_RADIUS = 0.5          # agent and target are spheres of radius 0.5 (Section IV-A)
TARGET_RADIUS = 0.5
HEIGHT_Y = 0.5            # the constant Y of every body; kept in the observation as the paper does
AGV_MASS = 1.0            # ML-Agents' RollerBall agent
FORCE_MAX = 10.0          # newtons; action 1.0 = RollerBall's force multiplier 10
TOP_SPEED = 4.0           # m/s reached under a full, held force (set through the damping below)
PHYSICS_DT = 0.02         # s; Unity's fixed time step
DECISION_PERIOD = 5       # physics steps per decision, action held (ML-Agents DecisionRequester's
                          # default; the paper gives none: README, What differs from the paper)
# Linear damping: pymunk multiplies velocities by DAMPING**dt each step, then adds F/m*dt.
# At top speed the two balance: v = v*DAMPING**dt + F/m*dt  =>  DAMPING**dt = 1 - F*dt/(m*v).
DAMPING = (1.0 - FORCE_MAX * PHYSICS_DT / (AGV_MASS * TOP_SPEED)) ** (1.0 / PHYSICS_DT)
HEADING_MIN_SPEED = 0.05  # m/s; below this the forward sensor keeps its last heading
WALL_THICKNESS = 1.0
# pymunk finds a contact only once bodies overlap, so a fast AGV sinks up to one physics step
# into a box before it is pushed back. Full force on both axes drives it at TOP_SPEED * sqrt(2)
# = 5.66 m/s, and against a shelf's corner all of that speed is along the contact normal. So
# walls and shelves get a collision skin of one such step (11 cm), like PhysX's contact offset
# in Unity: the AGV stays out of the boxes the rays see, whichever way it drives.
CONTACT_SKIN = math.hypot(TOP_SPEED, TOP_SPEED) * PHYSICS_DT
R_GOAL = 5.0              # Eq. (2): reward on the decision that touches the target
WALL, AGV, TARGET = 1, 2, 3  # pymunk collision types; also categories 1 << type for filters

# Ray sensors (Section II): 10 rays over 360 degrees and 7 rays over 120 degrees facing forward,
# as offsets from the heading. ML-Agents encodes each ray as [one-hot tag..., nothing hit, dist].
RAY_OFFSETS = np.deg2rad(np.concatenate([np.arange(10) * 36.0, np.linspace(-60.0, 60.0, 7)]))
NUM_RAYS = len(RAY_OFFSETS)                      # 17
TAGS = ("wall", "target")                        # shelves are tagged "wall"
RAY_FEATURES = len(TAGS) + 2                     # [hit wall, hit target, nothing hit, dist/len]
OBS_DIM = 8 + NUM_RAYS * RAY_FEATURES            # 8 internal + 68 ray = 76
TARGET_OBS = ("world", "agent")   # obs 3:6, the target: where it is, or where from the AGV


@dataclasses.dataclass(frozen=True)
class Scene:
    """A warehouse layout: a square walled arena centred on the origin.

    side       -- arena side length in metres (the walls' inner faces are at +-side/2)
    start      -- (x, z) where the AGV starts every episode
    targets    -- candidate target spots (x, z); one is drawn uniformly at each reset, so a
                  scene with one spot is "static" and one with several is "dynamic"
    shelves    -- axis-aligned rectangles (x_min, z_min, x_max, z_max): static obstacles that
                  the rays see as walls
    max_steps  -- MaxStep: decisions before an episode is truncated; also sets Eq. (2)'s
                  per-step penalty -1/MaxStep
    ray_length -- length of every ray in metres; a ray that hits nothing reads distance 1
    AGVArena and run() refuse a scene whose sizes and places make no sense (check_scene)."""
    name: str
    side: float
    start: tuple
    targets: tuple
    shelves: tuple
    max_steps: int
    ray_length: float

    @property
    def boxes(self):
        """Every obstacle as (x_min, z_min, x_max, z_max): the four walls, then the shelves."""
        h, w = self.side / 2, WALL_THICKNESS
        walls = ((-h - w, -h - w, h + w, -h), (-h - w, h, h + w, h + w),
                 (-h - w, -h, -h, h), (h, -h, h + w, h))
        return walls + tuple(self.shelves)


# Start, target spots and MaxStep are the paper's (Section IV-B, IV-C). The paper gives no
# obstacle layout, so the shelves are ours: warehouse racks placed so that every straight line
# from the start to a target is blocked and the agent must plan a way around.
SIMPLE_SHELVES = ((-8.0, -5.0, -3.0, -4.0), (-0.5, -7.5, 0.5, 1.0),
                  (3.0, 2.0, 8.0, 3.0), (-7.0, 3.0, -2.0, 4.0))
COMPLEX_SHELVES = ((-18.0, -6.0, -8.0, -5.0), (-4.0, -18.0, -3.0, -4.0), (6.0, -14.0, 7.0, 8.0),
                   (-12.0, 4.0, 2.0, 5.0), (10.0, 8.0, 18.0, 9.0), (-16.0, 10.0, -10.0, 11.0),
                   (10.0, -10.0, 18.0, -9.0))
MAZE_SHELVES = ((-10.0, -4.0, 6.5, -3.0),   # bottom aisle: the way up is at its far right
                (-6.5, 3.0, 10.0, 4.0),     # middle aisle: the way up is at its far left
                (-1.0, -1.0, 0.0, 3.0),     # a rack under it: the bay on its right is a dead end
                (3.0, 6.0, 4.0, 10.0))      # top aisle: round one more rack to the target
SCENES = {s.name: s for s in [
    Scene("simple_static", 20.0, (-5.0, -8.0), ((5.0, -1.5),), SIMPLE_SHELVES, 2000, 20.0),
    Scene("simple_dynamic", 20.0, (-5.0, -8.0), ((5.0, -1.5), (-8.0, -1.0)), SIMPLE_SHELVES,
          2000, 20.0),
    Scene("complex_static", 40.0, (-12.0, -16.0), ((17.0, 15.0),), COMPLEX_SHELVES, 3000, 40.0),
    Scene("complex_dynamic", 40.0, (-12.0, -16.0), ((15.0, 2.0), (15.0, -17.0), (-17.0, 15.0)),
          COMPLEX_SHELVES, 4000, 40.0),
    # Beyond the paper, a scene that needs exploration: three aisles joined at alternate ends,
    # about 55 m of driving for 22 m as the crow flies, and a dead-end bay right under the
    # target that a greedy driver heads for. A random policy never gets there (0 of 200).
    Scene("warehouse_maze", 20.0, (-8.0, -8.0), ((8.0, 7.0),), MAZE_SHELVES, 3000, 20.0),
]}


def get_scene(scene):
    """A Scene from a name in SCENES, or a Scene passed through unchanged."""
    if isinstance(scene, Scene):
        return scene
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; valid scenes: {', '.join(SCENES)}")
    return SCENES[scene]


def scene_from_dict(d):   # the layout a checkpoint trained on, from dataclasses.asdict(scene)
    return check_scene(Scene(**d))


def cast_rays(origins, angles, half, boxes, centres, radius, ray_length):
    """Exact 2-D ray casting for every env and ray at once (no loop over rays).

    origins (n, 2) ray starts inside the walls |x|, |z| <= half; angles (n, R) ray directions
    in radians from +x towards +z; boxes (K, 4) shelves shared by all envs; centres (n, 2) one
    circle per env (its target). Returns distance (n, R) to the first hit (inf if none within
    ray_length) and what was hit (n, R): 0 = wall, 1 = target, 2 = nothing."""
    dx, dz = np.cos(angles), np.sin(angles)                          # (n, R)
    # Slab method: the ray is inside a box between its last entry and its first exit. The boxes
    # run along the first axis, not the last: numpy takes a min over a short last axis slowly.
    box_x0, box_z0, box_x1, box_z1 = boxes.T[:, :, None, None]        # (K, 1, 1) each
    with np.errstate(divide="ignore", invalid="ignore"):
        ix, iz = 1.0 / dx, 1.0 / dz                                   # (n, R)
        tx0 = (box_x0 - origins[:, :1]) * ix                          # (K, n, R)
        tx1 = (box_x1 - origins[:, :1]) * ix
        tz0 = (box_z0 - origins[:, 1:]) * iz
        tz1 = (box_z1 - origins[:, 1:]) * iz
        t_in = np.fmax(np.fmin(tx0, tx1), np.fmin(tz0, tz1))         # fmin/fmax skip the NaN
        t_out = np.fmin(np.fmax(tx0, tx1), np.fmax(tz0, tz1))        # of 0 * inf (ray on a face)
        t_in = np.maximum(t_in, 0.0)   # a ray that starts inside a box hits it at once
        # a hit where the ray's stretch in the box is not empty (which also puts t_out >= 0)
        t_box = np.where(t_in <= t_out, t_in, np.inf).min(0, initial=np.inf)   # K may be 0
        # The walls, seen from inside: the ray leaves the square through the face it heads for.
        t_box = np.fmin(t_box, np.fmin((np.copysign(half, dx) - origins[:, :1]) / dx,
                                       (np.copysign(half, dz) - origins[:, 1:]) / dz))
    # Ray-circle: |o + t d - c|^2 = r^2, nearest root t >= 0.
    oc = origins - centres                                            # (n, 2)
    b = dx * oc[:, :1] + dz * oc[:, 1:]
    c = (oc ** 2).sum(-1, keepdims=True) - radius ** 2
    disc = b ** 2 - c
    t_circ = -b - np.sqrt(np.maximum(disc, 0.0))
    t_circ = np.where((disc >= 0) & (t_circ >= 0), t_circ, np.inf)
    t_circ = np.where((c <= 0), 0.0, t_circ)                          # origin inside circle
    dist = np.minimum(t_box, t_circ)
    kind = np.where(t_circ < t_box, 1, 0)
    too_far = dist > ray_length
    return np.where(too_far, np.inf, dist), np.where(too_far, 2, kind)


class AGVArena:
    """`num_envs` independent copies of one scene, stepped together (Gymnasium vector API).

    All copies share one pymunk Space, side by side and far enough apart that they never touch,
    so one `space.step` advances them all. Each decision holds the action for `decision_period`
    physics steps of PHYSICS_DT seconds, as ML-Agents' DecisionRequester does.

    Action: (num_envs, 2) floats, force along x and z as a fraction of FORCE_MAX; values outside
    [-1, 1] are clipped (the learner may sample outside; only the env clips).

    Observation: float32 (num_envs, 76), in the paper's order:
      [0:3]   agent position (x, 0.5, z)        [3:6] target position (x, 0.5, z); with
              target_obs="agent", the target's x and z relative to the AGV's (beyond the paper)
      [6:8]   agent velocity (x, z)
      [8:76]  17 rays x [hit wall, hit target, nothing hit, distance / ray_length]:
              rays 0-9   (obs 8:48)  at heading + 0, 36, ..., 324 degrees (360-degree sensor)
              rays 10-16 (obs 48:76) at heading - 60, -40, ..., +60 degrees (forward sensor)
              The heading is the direction of the last non-negligible velocity (+z at start),
              angles counted from +x towards +z. Nothing hit reads [0, 0, 1, 1].

    Reward, Eq. (2): -1/MaxStep every decision; R_GOAL on the decision whose physics steps
    bring the agent to touch the target (centre distance <= 1.0), which terminates the episode.
    MaxStep decisions truncate it. A finished copy restarts at once (same-step auto-reset): the
    returned obs is the first of its new episode, info["final_obs"] the obs it ended in (for
    unfinished copies, the returned obs) and info["_final_obs"] says which copies finished;
    info["episode"] = {"r": return, "l": length, "spot": the target's index in scene.targets}
    is valid where info["_episode"] (the same mask) is True, as in Gymnasium's
    RecordEpisodeStatistics."""

    def __init__(self, scene, num_envs=1, seed=None, target_obs="world",
                 decision_period=DECISION_PERIOD):
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if target_obs not in TARGET_OBS:
            raise ValueError(f"unknown target_obs {target_obs!r}; valid: {', '.join(TARGET_OBS)}")
        if int(decision_period) != decision_period or not 1 <= decision_period <= 100:
            raise ValueError(f"decision_period must be an integer in [1, 100], got "
                             f"{decision_period!r}")
        self.target_obs, self.decision_period = target_obs, int(decision_period)
        self.scene = check_scene(get_scene(scene))   # check_scene, the flood fill: after train()
        warn_if_unreachable(self.scene, self.decision_period)
        self.num_envs = n = int(num_envs)
        self.shelves = np.array(self.scene.shelves, dtype=np.float64).reshape(-1, 4)
        self.spots = np.array(self.scene.targets, dtype=np.float64)
        self.space = pymunk.Space()
        self.space.damping = DAMPING
        self.space.collision_slop = 0.005          # pymunk's default 0.1 lets bodies sink in
        spacing = self.scene.side + 4 * WALL_THICKNESS
        self.origins = np.stack([np.arange(n) * spacing, np.zeros(n)], axis=1)
        self.bodies, self.target_bodies = [], []
        for i, (ox, oz) in enumerate(self.origins):
            for x0, z0, x1, z1 in self.scene.boxes:
                box = pymunk.Poly.create_box_bb(self.space.static_body, pymunk.BB(
                    ox + x0, oz + z0, ox + x1, oz + z1), radius=CONTACT_SKIN)
                self._add_shape(box, WALL, i)
            body = pymunk.Body(AGV_MASS, math.inf)  # infinite moment: the AGV does not rotate
            self.space.add(body)
            self._add_shape(pymunk.Circle(body, AGV_RADIUS), AGV, i)
            self.bodies.append(body)
            # The target is a sensor: it reports a touch but is not a physical obstacle.
            target = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            self.space.add(target)
            self._add_shape(pymunk.Circle(target, TARGET_RADIUS), TARGET, i).sensor = True
            self.target_bodies.append(target)
        self._touched = np.zeros(n, dtype=bool)
        self.space.on_collision(AGV, TARGET, begin=self._on_touch)
        # pymunk.batch reads or writes a field of every body of the space in one call, a row
        # per body in the space's own order; _rows picks the AGVs' rows out of it.
        order = pymunk.batch.Buffer()
        pymunk.batch.get_space_bodies(self.space, pymunk.batch.BodyFields.BODY_ID, order)
        order = list(memoryview(order.int_buf()).cast("P"))
        self._rows = np.array([order.index(body.id) for body in self.bodies])
        self._forces = np.zeros((len(order), 2))        # FORCE rows; targets and walls get 0
        self._force_buffer, self._state_buffer = pymunk.batch.Buffer(), pymunk.batch.Buffer()
        self._force_buffer.set_float_buf(self._forces)  # a view: writing _forces updates it
        self.target_positions, self.spot = np.zeros((n, 2)), np.zeros(n, dtype=np.int64)
        self.headings = np.full(n, math.pi / 2)
        self.steps = np.zeros(n, dtype=np.int64)
        self.returns = np.zeros(n)
        self.rng = np.random.default_rng(seed)
        self.ready = False   # the copies have no episode (and no target) before reset()

    def _add_shape(self, shape, kind, copy_index):
        shape.collision_type, shape.copy_index = kind, copy_index
        shape.filter = pymunk.ShapeFilter(categories=1 << kind)
        shape.friction = 0.0     # a rolling ball slides along a wall without friction
        self.space.add(shape)
        return shape

    def _on_touch(self, arbiter, space, data):
        """pymunk calls this in the physics step in which an AGV first touches its target."""
        self._touched[arbiter.shapes[0].copy_index] = True

    # --- state readable as arrays (local x, z of each copy) ---------------------------------
    def _state(self):
        """Position and velocity of every AGV, (num_envs, 4), in one pymunk.batch call."""
        self._state_buffer.clear()
        pymunk.batch.get_space_bodies(self.space, pymunk.batch.BodyFields.POSITION |
                                      pymunk.batch.BodyFields.VELOCITY, self._state_buffer)
        return np.frombuffer(self._state_buffer.float_buf()).reshape(-1, 4)[self._rows]

    @property
    def positions(self):
        return self._state()[:, :2] - self.origins

    @property
    def velocities(self):
        return self._state()[:, 2:]

    def _reset_copies(self, idx):
        """Put the copies in idx back at the start, at rest, and draw their targets."""
        self.spot[idx] = self.rng.integers(len(self.spots), size=len(idx))   # which target
        self.target_positions[idx] = self.spots[self.spot[idx]]
        for i in idx:
            body = self.bodies[i]
            body.position = tuple(self.origins[i] + self.scene.start)
            body.velocity = (0.0, 0.0)
            body.force = (0.0, 0.0)
            self.target_bodies[i].position = tuple(self.origins[i] + self.target_positions[i])
        self.headings[idx] = math.pi / 2
        self.steps[idx] = 0
        self.returns[idx] = 0.0

    def reset(self, seed=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._reset_copies(np.arange(self.num_envs))
        self.ready = True
        return self._observe(np.arange(self.num_envs)), {}

    def _observe(self, idx, state=None, headings=None, goal=None):
        """The 76-float observations of the copies idx (the class docstring has the layout), as
        they are now, or in a given `state` (rows of x, z, vx, vz as _state gives them),
        `headings` and `goal` (target positions), one row per entry of idx."""
        state = self._state()[idx] if state is None else state
        headings = self.headings[idx] if headings is None else headings
        goal = self.target_positions[idx] if goal is None else goal
        pos, vel = state[:, :2] - self.origins[idx], state[:, 2:]
        n, y = len(pos), np.full((len(pos), 1), HEIGHT_Y)
        seen = goal - pos if self.target_obs == "agent" else goal   # Config.target_obs
        dist, kind = cast_rays(pos, headings[:, None] + RAY_OFFSETS, self.scene.side / 2,
                               self.shelves, goal, TARGET_RADIUS, self.scene.ray_length)
        rays = np.zeros((n, NUM_RAYS, RAY_FEATURES))
        rays[np.arange(n)[:, None], np.arange(NUM_RAYS), kind] = 1.0   # one-hot wall/target/none
        rays[..., 3] = np.minimum(dist / self.scene.ray_length, 1.0)
        return np.concatenate([pos[:, :1], y, pos[:, 1:], seen[:, :1], y, seen[:, 1:], vel,
                               rays.reshape(n, -1)], axis=1).astype(np.float32)

    def step(self, actions):
        if not self.ready:
            raise RuntimeError("AGVArena.step() before reset(): call reset() to start episodes")
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError("actions contain NaN or inf")
        self._forces[self._rows] = np.clip(a, -1.0, 1.0) * FORCE_MAX
        self._touched[:] = False
        for _ in range(self.decision_period):   # the action is held for the whole decision
            pymunk.batch.set_space_bodies(    # pymunk clears forces after every step
                self.space, pymunk.batch.BodyFields.FORCE, self._force_buffer)
            self.space.step(PHYSICS_DT)       # may call _on_touch
        touched = self._touched.copy()
        state = self._state()
        vel = state[:, 2:]
        moving = (vel ** 2).sum(1) > HEADING_MIN_SPEED ** 2
        self.headings[moving] = np.arctan2(vel[moving, 1], vel[moving, 0])
        self.steps += 1
        reward = np.where(touched, R_GOAL, -1.0 / self.scene.max_steps)    # Eq. (2)
        self.returns += reward
        terminated = touched
        truncated = ~touched & (self.steps >= self.scene.max_steps)
        done = terminated | truncated
        info = {"_final_obs": done, "_episode": done,
                "episode": {"r": self.returns.copy(), "l": self.steps.copy(),
                            "spot": self.spot.copy()}}
        idx = np.flatnonzero(done)
        if len(idx) == 0:
            obs = self._observe(np.arange(self.num_envs), state)
            info["final_obs"] = obs.copy()
        else:   # the finished copies restart: the obs they ended in, then their new first obs
            info["final_obs"], obs = self._restart(idx, state)
        return obs, reward, terminated, truncated, info

    def _restart(self, idx, state):
        """The copies idx have finished: restart them, and return (final_obs, obs), the obs
        every copy ended the decision in, and the same with the restarted copies' first obs of
        their new episode. One ray cast sees both: rays cost numpy's fixed cost per call more
        than their arithmetic, so two casts would cost nearly twice one."""
        everyone, n = np.arange(self.num_envs), self.num_envs
        ended = state, self.headings.copy(), self.target_positions.copy()
        self._reset_copies(idx)
        started = self._state()[idx], self.headings[idx], self.target_positions[idx]
        both = self._observe(np.concatenate([everyone, idx]), *map(np.concatenate,
                                                                   zip(ended, started)))
        obs = both[:n].copy()
        obs[idx] = both[n:]
        return both[:n], obs


# =============================================================================================
# Section III -- RND (Eq. 3) and PPO (Eqs. 4-6)
# =============================================================================================
# Names: a normaliser object ends in _norm (obs_norm, r_e_norm, r_i_norm), its .normalise(x)
# gives x normalised, and a normalised array ends in _hat, as the paper's r_e_hat and r_i_hat
# (s_hat: normalised observations). f_hat, the predictor, keeps the paper's name.

OBS_CLIP = 5.0   # normalised observations are clipped to [-5, 5], as in the RND paper


class RunningMeanStd:
    """Running mean and variance of a stream of arrays (Chan et al.'s parallel update). With a
    finite `window` the count stops growing there, so an update of n values weighs
    n / (window + n) against the past: the statistics follow about the last `window` values."""

    def __init__(self, shape=(), window=math.inf):
        self.mean, self.var, self.count, self._std = np.zeros(shape), np.ones(shape), 1e-4, None
        self.window = window

    def update(self, x):
        x = np.asarray(x, dtype=np.float64).reshape(-1, *self.mean.shape)
        mean, var, n = x.mean(0), x.var(0), len(x)
        delta, total = mean - self.mean, self.count + n
        self.mean = self.mean + delta * n / total
        self.var = (self.var * self.count + var * n + delta ** 2 * self.count * n / total) / total
        self.count, self._std = min(total, self.window), None

    def normalise(self, x, clip=OBS_CLIP):
        """(x - mean) / std, clipped to [-clip, clip]: the RND paper's observation normalisation."""
        if self._std is None:   # computed once per update of the statistics, not per call
            self._std = np.sqrt(self.var + 1e-8)
        return np.clip((x - self.mean) / self._std, -clip, clip).astype(np.float32)


class RewardNormaliser:
    """Divides a reward stream by the running std of its discounted return (lines 13-14).

    The RND paper's recipe: keep a per-env discounted sum R <- gamma R + r, track its variance
    over time and envs, and scale rewards by 1 / std(R) so that one reward scale fits any task.
    The sum runs on across episode ends (RND's non-episodic view); it only sets a scale."""

    def __init__(self, num_envs, gamma, window=math.inf):
        self.ret, self.gamma, self.rms = np.zeros(num_envs), gamma, RunningMeanStd(window=window)

    def update(self, rewards):
        """rewards (T, num_envs) in time order: the discounted sums go on, their std follows."""
        returns = np.empty_like(rewards)
        for t, r in enumerate(rewards):
            self.ret = self.gamma * self.ret + r
            returns[t] = self.ret
        self.rms.update(returns)

    def normalise(self, rewards):
        return rewards / self.scale

    @property
    def scale(self):
        """What rewards are divided by: the running std of the discounted return (a float64,
        so that a float32 r_i is divided in float64, too)."""
        return np.sqrt(self.rms.var + 1e-8)


class MLP(nn.Sequential):
    """Linear layers with orthogonal init (the PPO implementation details) and `act` between."""

    def __init__(self, sizes, act=nn.Tanh, out_gain=1.0):
        layers = []
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            last = i == len(sizes) - 2
            layer = nn.Linear(a, b)
            nn.init.orthogonal_(layer.weight, out_gain if last else math.sqrt(2))
            nn.init.zeros_(layer.bias)
            layers += [layer] if last else [layer, act()]
        super().__init__(*layers)


class ActorCritic(nn.Module):
    """pi_theta(a|s): a Gaussian over the 2 forces with a state-independent log-std; V(s), with
    `heads` = 2 a value for each reward stream, V_e(s) and V_i(s), on one shared body.

    The env receives the sample clipped to [-1, 1]; PPO stores the unclipped sample and its
    log-prob, so Eq. (5)'s ratio compares probabilities of the same action. `std_max` > 0 caps
    the std: noise wider than the action box is mostly clipped away by the env."""

    def __init__(self, hidden=128, layers=2, std_max=0.0, heads=1):
        super().__init__()
        self.actor = MLP([OBS_DIM] + [hidden] * layers + [2], out_gain=0.01)
        self.critic = MLP([OBS_DIM] + [hidden] * layers + [heads], out_gain=1.0)
        self.log_std = nn.Parameter(torch.zeros(2))
        self.log_std_max = math.log(std_max) if std_max > 0 else math.inf
        self.heads = heads

    def value(self, s):
        """V(s), one column per value head: (..., heads)."""
        return self.critic(s)

    def pi(self, s):
        """pi_theta(.|s): a Normal over the 2 forces, its mean from the actor, its std the same
        in every state (torch.distributions.Normal: log_prob(a), entropy(), mean)."""
        return torch.distributions.Normal(self.actor(s), self.std(), validate_args=False)

    def std(self):
        """The std of each force: exp(log_std), at most std_max. A log_std pushed past the cap
        gets no gradient through the clamp, so the std stays at the cap from then on."""
        return self.log_std.clamp(max=self.log_std_max).exp()


# The observation columns RND's networks see (Config.rnd_input). "all" is the paper's: the whole
# normalised observation, 68 of whose 76 numbers are rays, and rays in one aisle look like rays
# in the next. "position" is the AGV's and the target's x, z (columns 0, 2, 3, 5; with target_obs
# "agent", the target's from the AGV): novel then means a place not yet visited with this target.
RND_INPUTS = {"all": list(range(OBS_DIM)), "position": [0, 2, 3, 5]}


class RND(nn.Module):
    """Random Network Distillation: a fixed random target f(s; phi) and a predictor
    f_hat(s; phi_hat), both R^76 -> R^k (or from the columns `inputs` names, RND_INPUTS).
    Eq. (3): r_i = ||f_hat(s) - f(s)||^2 is large on states unlike those f_hat was trained on,
    i.e. on novel states."""

    def __init__(self, hidden=64, k=64, inputs="all", target_scale=1.0):
        super().__init__()
        self.cols = None if inputs == "all" else RND_INPUTS[inputs]
        weight = torch.tensor([target_scale if c in (3, 5) else 1.0 for c in RND_INPUTS[inputs]])
        self.weight = None if target_scale == 1.0 else weight   # Config.rnd_target_scale
        sizes = [len(RND_INPUTS[inputs]), hidden, hidden, k]
        self.f = MLP(sizes, act=nn.LeakyReLU, out_gain=math.sqrt(2))
        self.f_hat = MLP(sizes, act=nn.LeakyReLU, out_gain=math.sqrt(2))
        self.f.requires_grad_(False)  # phi stays as initialised, throughout training

    def seen(self, s):
        """The part of the observations s that f and f_hat see."""
        x = s if self.cols is None else s[..., self.cols]
        return x if self.weight is None else x * self.weight.to(x.device)

    def r_i(self, s, f_s=None):
        """Eq. (3), one value per state. f_s: f of what RND sees of s, if it is already known
        (phi never changes, so training computes it once per iteration, not per predictor step)."""
        x = self.seen(s)
        return (self.f_hat(x) - (self.f(x) if f_s is None else f_s)).pow(2).sum(-1)


def gae(r, v, v_next, terminated, done, gamma, lam):
    """Advantages A_t and returns A_t + V(s_t) by generalised advantage estimation.

    r, v (T, num_envs): rewards and V(s_t); v_next: V(s_{t+1}), where an episode was cut at t
    the value of its final obs; terminated, done: booleans (done = terminated or truncated).
    A terminated episode has no future: its v_next is multiplied by 0, whatever it holds. A
    truncated one was cut by MaxStep, so its future is bootstrapped from V(final obs). The
    recursion stops at any end.
    Eq. (4) of the paper (its discount is called beta there, its sum starts at t' > t; the usual
    one, here, at t' = t) is the lam = 1 case: A_t = sum_{t' >= t} gamma^(t'-t) r_t' - V(s_t),
    bootstrapped at the horizon."""
    delta = r + gamma * v_next * (1.0 - terminated) - v   # the TD errors, for all t at once
    carry = gamma * lam * (1.0 - done)   # how much of A_t+1 flows back into A_t: 0 at an end
    adv, last = np.zeros_like(r), 0.0
    for t in reversed(range(len(r))):   # A_t = delta_t + gamma lam A_t+1, within an episode
        last = delta[t] + carry[t] * last
        adv[t] = last
    return adv, adv + v


def ppo_loss(logp, logp_old, adv, clip_eps):
    """Negative of Eq. (6): L = E[min(ratio A, clip(ratio, 1-eps, 1+eps) A)], ratio = Eq. (5)."""
    ratio = (logp - logp_old).exp()                                   # Eq. (5)
    return -torch.min(ratio * adv, ratio.clamp(1 - clip_eps, 1 + clip_eps) * adv).mean()


def bounds_loss(mu):
    """sum over forces of max(|mu| - 1, 0)^2, mean over the batch: 0 inside the action box.
    The env clips actions to [-1, 1], so a mean beyond it gives the same force whatever noise is
    drawn, and the policy gradient has nothing to pull it back; this does."""
    return (mu.abs() - 1).clamp(min=0).pow(2).sum(-1).mean()


def total_loss(agent, mb, cfg, clip_eps, ent_coef):
    """Line 19's loss on a minibatch: Eq. (6)'s clipped policy loss (epsilon `clip_eps`), plus
    the critic's squared error (summed over value heads), minus `ent_coef` times the entropy,
    plus the bounds penalty. Returns the loss and its terms."""
    pi = agent.pi(mb["s_hat"])
    logp = pi.log_prob(mb["a"]).sum(-1)   # of the 2 independent forces
    adv = mb["adv"]
    if cfg.adv_norm == "minibatch":
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    policy_loss = ppo_loss(logp, mb["logp"], adv, clip_eps)
    value_loss = 0.5 * (agent.value(mb["s_hat"]) - mb["ret"]).pow(2).sum(-1).mean()
    # the entropy is the same in every state (so is the std): one Normal's, not a batch's
    entropy = torch.distributions.Normal(0.0, agent.std(), validate_args=False).entropy().sum()
    loss = (policy_loss + cfg.vf_coef * value_loss - ent_coef * entropy
            + cfg.bound_coef * bounds_loss(pi.mean))
    return loss, dict(policy_loss=policy_loss, value_loss=value_loss, entropy=entropy, logp=logp)


# =============================================================================================
# Algorithm 1 -- RND-PPO (rnd_ppo; the PPO baseline, ppo, is the same loop without r_i, and
# rnd_ppo_count adds an episodic count to r_i, beyond the paper)
# =============================================================================================
# The paper's pseudocode (21 numbered lines), in our words:
#   1      inputs: E epochs, minibatch size B, M iterations, N_pre predictor steps, and the
#          paper's N, decisions per iteration: our T (num_steps), in each of num_envs arenas
#   2-3    initialise the policy and critic theta, RND's target phi and predictor phi_hat
#   4      for m = 1 to M:
#   5        collect T_m = {s_t, s_t+1, a_t, r_e_t} by running pi_theta
#   6        update the observation normalisation parameters with T_m
#   7-12     for N_pre steps: r_i = ||f_hat(s_t+1) - f(s_t+1)||^2 (Eq. 3), Adam on phi_hat
#   13-14    normalise r_i and r_e
#   15       total reward r = alpha r_e_hat + beta r_i_hat
#   16       advantages A_t with the value V (Eq. 4)
#   17-20    for E epochs, for each minibatch of B: maximise L(theta) of Eq. (6) with Adam
#   21     end for
# Where the defaults differ from the paper's text or, where it is silent, from ML-Agents'
# defaults (which made its numbers); each with its source and the flag of the other way.
# ML-Agents as read in Unity-Technologies/ml-agents, ml-agents/mlagents/trainers/: settings.py
# (defaults), ppo/trainer.py (the advantages' mean), trainer/on_policy_trainer.py (their
# normalisation, the minibatches), ppo/optimizer_torch.py (losses, schedules),
# torch_entities/components/reward_providers/rnd_reward_provider.py, torch_entities/layers.py.
#   the budget  300k steps, the study 1M (the paper's); its text and axes say "episodes" where
#               ML-Agents counts decisions, and 0.18M episodes of 280 steps would be 50M steps: we
#               read steps (--total-timesteps)
#   line 6      a running normaliser, warmed up by 2,048 random decisions (the RND paper;
#               --warmup-steps 0 is line 6 as written), clipped to [-5, 5] (no flag); ML-Agents
#               normalises only with normalize: true, off by default (no flag)
#   lines 7-12  r_i once on every s_t+1 of T_m, then N_pre steps on minibatches of it: lines 8-9's
#               fresh samples are T_m's (RND's implementations; ML-Agents: a step on each PPO
#               minibatch, r_i summed over k and never normalised; no flag)
#   line 13     r_i's return std over about the last 10,240 returns (ours, rounds 4 and 8;
#               --r-i-window 0: over the whole run, RND's recipe)
#   line 14     r_e as Eq. (2) gives it (ML-Agents; --norm-r-e)
#   lines 15-16 a value head per reward, line 15's sum taken over their advantages (ML-Agents'
#               heads; --value-heads 1); ML-Agents averages them and normalises them over T_m
#               (--adv-norm ml-agents); r_e's discount 0.999 (ours, rounds 8 and 12; ML-Agents:
#               0.99, --gamma 0.99); GAE lambda 0.95 (ML-Agents; Eq. 4 is --gae-lambda 1)
#   lines 17-20 minibatches of transitions, not episodes (PPO's implementations; no flag); line 19
#               adds to Eq. (6) the critic's error (--vf-coef; ML-Agents clips it with epsilon: no
#               flag), an entropy bonus (ML-Agents; --ent-coef 0) and a penalty on a mean outside
#               the action box (ours, round 1; --bound-coef 0); each step's gradient norm clipped to
#               0.5 (the PPO implementation details; ML-Agents clips none: --max-grad-norm 1e9); Eq.
#               (5)'s ratio of the two forces' joint probability (ML-Agents clips it per force; no
#               flag)
#   the policy  a std capped at 1 by a clamp, so a std pushed above it stays at 1 (ours, round 2;
#               --std-max 0); the env clips the sample to [-1, 1] (ML-Agents sends clamp(a, -3, 3) /
#               3; no flag); constant step size, epsilon and entropy weight (ours, round 9;
#               ML-Agents decays all three: --lr-decay ml-agents)
#   sizes       B 256, T_m 16 x 64, entropy 0.01, predictor lr 1e-3, beta 2 on r_i_hat, f and f_hat
#               76 -> 64 -> 64 -> k = 64 (ours, rounds 1-2; ML-Agents: 1024, 10240, 5e-3, 1e-4,
#               strength 1.0 on raw r_i (0.01 in its PyramidsRND example), 76 -> 128 -> 128; each
#               its flag); tanh in theta, LeakyReLU in f and f_hat, and Adam's eps 1e-5 for theta
#               (ML-Agents: Swish in all, and torch's 1e-8; no flag)
#   the arena   5 physics steps per decision (ML-Agents' DecisionRequester; the paper gives none:
#               --decision-period), chosen as at 2 and 1 the PPO baseline fails simple_static, which
#               the paper's PPO solves; MaxStep counts decisions
# rnd_ppo_count also divides r_i by the root of this episode's visits to the AGV's cell
# (EpisodicCount after train(), NGU's count form; README: What RND does, How a run fails).

EPISODE_WINDOW = 100      # metrics average the last 100 finished episodes
SOLVED_RETURN = 4.8       # where the paper's curves end: 5 - (length - 1) / MaxStep, nearly always


def make_networks(cfg, device="cpu"):
    """Lines 2-3: the actor-critic (theta) and RND's f (phi) and f_hat (phi_hat), seeded."""
    torch.manual_seed(cfg.seed)
    return (ActorCritic(cfg.hidden, cfg.layers, cfg.std_max, value_heads(cfg)).to(device),
            RND(cfg.rnd_hidden, cfg.rnd_k, cfg.rnd_input, cfg.rnd_target_scale).to(device))


def value_heads(cfg):
    """cfg.value_heads for RND-PPO; 1 for PPO, which has no r_i."""
    return cfg.value_heads if cfg.algo in RND_ALGOS else 1


def schedule(cfg, global_step):
    """Line 19's step size, Eq. (6)'s epsilon and the entropy weight for the iteration that
    starts at global_step. --lr-decay lr: the step size falls linearly to 0; ml-agents: each
    falls linearly to ML-Agents' floor, 1e-10, 0.1 and 1e-5 (its DecayedValue, read in
    ml-agents/mlagents/trainers/ppo/optimizer_torch.py)."""
    left = 1.0 - global_step / cfg.total_timesteps   # of the budget, 1 at the start
    if cfg.lr_decay != "ml-agents":
        return cfg.lr * (left if cfg.lr_decay == "lr" else 1.0), cfg.clip_eps, cfg.ent_coef
    return tuple((x - floor) * left + floor for x, floor in (
        (cfg.lr, 1e-10), (cfg.clip_eps, 0.1), (cfg.ent_coef, 1e-5)))


def collect(arena, agent, obs_norm, obs, rng, T):
    """Line 5: T decisions of pi_theta in each of the arena's num_envs copies, from `obs`.
    Returns T_m, a dict of (T, num_envs, ...) arrays, and the observation to go on from.

    s_hat (s_t) is stored normalised, as the policy saw it: line 6 moves the statistics, and
    Eq. (5)'s ratio must compare the old and new policy on the same input. s_next (s_t+1) is
    stored raw: line 6 learns from it, and lines 7-12 normalise it afterwards."""
    num_envs, H, device = arena.num_envs, agent.heads, agent.log_std.device
    s_hat = np.zeros((T, num_envs, OBS_DIM), np.float32)
    s_next = np.zeros((T, num_envs, OBS_DIM), np.float32)   # the final obs where one ended
    a = np.zeros((T, num_envs, 2), np.float32)
    r_e, terminated, truncated = (np.zeros((T, num_envs)), np.zeros((T, num_envs), bool),
                                  np.zeros((T, num_envs), bool))
    episodes = []   # (return, length, reached the target, target spot) of each that ended
    mean, std = numpy_actor(agent.actor), agent.std().detach().cpu().numpy()   # (speed)
    for t in range(T):
        s_hat[t] = obs_norm.normalise(obs)
        mu = mean(s_hat[t])
        a[t] = mu + std * rng.standard_normal(mu.shape, dtype=np.float32)   # a_t ~ pi_theta(.|s_t)
        obs, r_e[t], terminated[t], truncated[t], info = arena.step(a[t])   # the env clips a_t
        s_next[t] = info["final_obs"]
        episodes += [(float(info["episode"]["r"][i]), int(info["episode"]["l"][i]),
                      bool(terminated[t, i]), int(info["episode"]["spot"][i]))
                     for i in np.flatnonzero(info["_episode"])]
    done = terminated | truncated
    # log pi(a_t|s_t) and V(s_t) of the policy that acted, for all of T_m in one pass: the
    # numbers Eq. (5)'s ratio is taken against.
    with torch.inference_mode():
        s_all = torch.as_tensor(s_hat.reshape(T * num_envs, OBS_DIM), device=device)
        pi = agent.pi(s_all)
        logp = pi.log_prob(torch.as_tensor(a.reshape(T * num_envs, 2), device=device)).sum(-1)
        v = agent.value(s_all).cpu().numpy().reshape(T, num_envs, H).astype(np.float64)
        v_last = agent.value(torch.as_tensor(obs_norm.normalise(obs), device=device)).cpu().numpy()
        # the values of the final observations that line 16 bootstraps from, in one pass
        v_final, finals = np.zeros((T, num_envs, H)), done if H == 2 else truncated
        if finals.any():
            v_final[finals] = agent.value(torch.as_tensor(obs_norm.normalise(s_next[finals]),
                                                          device=device)).cpu().numpy()
        # V(s_t+1) for line 16, three cases. The next state's value (V(obs) after the last):
        v_next = np.concatenate([v[1:], v_last[None]])
        # an episode cut by MaxStep would have gone on: its final observation's value
        v_next[truncated] = v_final[truncated]
        # r_i's head (H = 2) at every end: its return never ends (gae drops r_e's at a termination)
        v_next[terminated, 1:] = v_final[terminated, 1:]
        batch = dict(s_hat=s_hat, s_next=s_next, a=a, r_e=r_e, terminated=terminated,
                     truncated=truncated, done=done, logp=logp.cpu().numpy().reshape(T, num_envs),
                     mu=pi.mean, std=agent.std(), v=v, v_next=v_next, episodes=episodes)
    return batch, obs


def train_predictor(rnd, rnd_opt, s_next_hat, n_pre, batch_size, rng):
    """Lines 7-12: r_i of Eq. (3) on every s_t+1 of T_m, then N_pre Adam steps of f_hat on the
    distillation loss, the mean r_i of a minibatch of B. Lines 8-9 sample a_t ~ pi and
    s_t+1 ~ p: those samples are T_m's, so r_i is the novelty met while collecting. Returns
    r_i as it was before the steps, and each step's loss."""
    with torch.no_grad():
        f_s = rnd.f(rnd.seen(s_next_hat))   # the fixed target's, once for all of T_m
        r_i = rnd.r_i(s_next_hat, f_s)
    losses = []
    for _ in range(n_pre):
        mb = torch.as_tensor(rng.choice(len(s_next_hat), batch_size, replace=False))
        loss = rnd.r_i(s_next_hat[mb], f_s[mb]).mean()
        rnd_opt.zero_grad()
        loss.backward()
        rnd_opt.step()
        losses.append(loss.detach())
    return r_i, losses


def ppo_update(agent, opt, data, cfg, rng, clip_eps, ent_coef):
    """Lines 17-20: E epochs over T_m, each shuffled and cut into minibatches of B, an Adam step
    on line 19's loss for each. Returns, per epoch, what each minibatch's step saw: its loss
    terms, its log pi(a|s) and the old one (Eq. (5)'s ratio is their exp difference), detached."""
    epochs, n = [], len(data["s_hat"])
    for _ in range(cfg.epochs):
        # T_m shuffled once per epoch, then cut into minibatches of B: slices of the
        # shuffled copy are views, where gathering each minibatch would copy it again
        order = torch.as_tensor(rng.permutation(n))
        shuffled = {k: x.index_select(0, order) for k, x in data.items()}   # = x[order]
        steps = []
        for start in range(0, n, cfg.batch_size):
            mb = {k: x[start:start + cfg.batch_size] for k, x in shuffled.items()}
            loss, terms = total_loss(agent, mb, cfg, clip_eps, ent_coef)
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(agent.parameters(), cfg.max_grad_norm, foreach=True)
            opt.step()
            steps.append({k: x.detach() for k, x in terms.items()} | {"logp_old": mb["logp"]})
        epochs.append(steps)
    return epochs


def train(cfg, start=None):
    """Algorithm 1: trains cfg.algo on cfg.scene, and yields a record of each iteration m (the
    values its lines produced, and `state`, what a checkpoint holds). `start` is a checkpoint
    to go on from. It writes nothing, and it checks only the scene: AGVArena refuses a layout
    that makes no sense and warns if 4.8 is out of its reach. run() validates cfg first and
    keeps the records in files.

        for record in train(Config(total_timesteps=20_000)):
            print(record["m"], record["global_step"], record["r_i"].mean())
    """
    torch.set_num_threads(min(cfg.torch_threads, os.cpu_count() or 1))
    device = torch.device("cuda" if cfg.device == "cuda" or (
        cfg.device == "auto" and torch.cuda.is_available()) else "cpu")
    rnd_on = cfg.algo in RND_ALGOS
    beta = cfg.beta if rnd_on else 0.0   # the PPO baseline: no intrinsic reward
    T, num_envs, H, gamma = cfg.num_steps, cfg.num_envs, value_heads(cfg), cfg.gamma
    rng = np.random.default_rng(cfg.seed)   # actions' noise and minibatches
    arena = AGVArena(scene_from_dict(start["scene"]) if start else cfg.scene, num_envs,
                     seed=cfg.seed, target_obs=cfg.target_obs,
                     decision_period=cfg.decision_period)
    obs, _ = arena.reset()

    # Lines 1-3: cfg holds the inputs; M, the iterations, follows from the budget, after the
    # warm-up's random decisions (counted as steps). Initialise theta (policy and critic), phi
    # (f, fixed) and phi_hat (f_hat)
    warmup = math.ceil(cfg.warmup_steps / num_envs) * num_envs
    M = math.ceil((cfg.total_timesteps - warmup) / (num_envs * T))
    agent, rnd = make_networks(cfg, device)
    # line 19's and line 11's Adam; fused: one kernel for all the parameters, on a CPU too
    opt = torch.optim.Adam(agent.parameters(), lr=cfg.lr, eps=1e-5, fused=True)
    rnd_opt = torch.optim.Adam(rnd.f_hat.parameters(), lr=cfg.rnd_lr, fused=True)
    obs_norm = RunningMeanStd(OBS_DIM)
    r_e_norm = RewardNormaliser(num_envs, gamma)
    r_i_norm = RewardNormaliser(num_envs, cfg.gamma_i, cfg.r_i_window or math.inf)
    # (ours) r_i's episodic count: not in checkpoints, as a resumed run starts new episodes
    episodic = (EpisodicCount(num_envs, arena.scene.side, cfg.episodic_cell)
                if rnd_on and cfg.episodic_cell else None)
    state = dict(agent=agent, rnd=rnd, opt=opt, rnd_opt=rnd_opt, obs_norm=obs_norm,
                 r_e_norm=r_e_norm, r_i_norm=r_i_norm, rng=rng, arena=arena)
    if start:   # go on where a checkpoint stopped (run() has checked that it fits)
        global_step = restore(state, start)
    else:   # warm the observation statistics up with a random policy (RND's recipe)
        global_step = warmup
        for _ in range(warmup // num_envs):
            obs_norm.update(arena.step(rng.uniform(-1, 1, (num_envs, 2)))[0])
        obs, _ = arena.reset()

    # Line 4: for m = 1 to M; a resumed run starts after the m_done iterations its
    # checkpoint holds (M less those that the steps still to go need)
    m_done = M - math.ceil((cfg.total_timesteps - global_step) / (num_envs * T))
    for m in range(m_done + 1, M + 1):
        lr, clip_eps, ent_coef = schedule(cfg, global_step)   # constant, or --lr-decay's
        opt.param_groups[0]["lr"] = lr
        # Line 5: collect T_m = {s_t, s_t+1, a_t, r_e_t} by running pi_theta for T decisions
        batch, obs = collect(arena, agent, obs_norm, obs, rng, T)
        # Line 6: update the observation normalisation parameters with T_m
        obs_norm.update(batch["s_next"])
        # Lines 7-12: intrinsic reward r_i of Eq. (3) on s_t+1, and N_pre Adam steps of f_hat
        r_i, rnd_losses, r_i_counted, episodic_factor = np.zeros((T, num_envs)), [], None, None
        if rnd_on:
            s_next_hat = obs_norm.normalise(batch["s_next"].reshape(T * num_envs, OBS_DIM))
            r_i, rnd_losses = train_predictor(rnd, rnd_opt, torch.as_tensor(
                s_next_hat, device=device), cfg.n_pre, cfg.batch_size, rng)
            r_i = r_i.reshape(T, num_envs).cpu().numpy()
        if episodic:   # ours: r_i / sqrt(n), n this episode's decisions in the AGV's cell
            episodic_factor = episodic.factor(batch["s_next"][..., [0, 2]], batch["done"])
            r_i_counted = r_i * episodic_factor
        # Lines 13-14: normalise r_i (counted, with the count) by the running std of its
        # discounted return; r_e too with --norm-r-e, as the paper writes it (off:
        # figures/research.md, How a run fails)
        r_i_hat, r_e_hat = r_i if r_i_counted is None else r_i_counted, batch["r_e"]
        if rnd_on:
            r_i_norm.update(r_i_hat)
            r_i_hat = r_i_norm.normalise(r_i_hat)
        if cfg.norm_r_e:
            r_e_norm.update(r_e_hat)
            r_e_hat = r_e_norm.normalise(r_e_hat)
        # Lines 15-16: the total reward r = alpha r_e_hat + beta r_i_hat, and advantages with
        # the value (GAE; Eq. (4) is its lambda = 1 case). With two value heads (RND-PPO's
        # default, ML-Agents' way) line 15's sum is taken over the advantages of its two parts
        # instead, each with its own discount: r_e's ends with the episode, r_i's does not
        # (never terminated, only bootstrapped), so reaching the target does not cost the
        # curiosity still to come. PPO, and --value-heads 1, take the paper's lines as written.
        v, v_next, term, done = batch["v"], batch["v_next"], batch["terminated"], batch["done"]
        if H == 1:
            r = cfg.alpha * r_e_hat + beta * r_i_hat                       # line 15
            adv, ret = gae(r, v[..., 0], v_next[..., 0], term, done, gamma, cfg.gae_lambda)
            ret = ret[..., None]
        else:
            r = None   # line 15's sum is the sum of the two advantages, below
            adv_e, ret_e = gae(cfg.alpha * r_e_hat, v[..., 0], v_next[..., 0], term, done,
                               gamma, cfg.gae_lambda)
            adv_i, ret_i = gae(beta * r_i_hat, v[..., 1], v_next[..., 1], np.zeros_like(done),
                               done, cfg.gamma_i, cfg.gae_lambda)
            adv, ret = adv_e + adv_i, np.stack([ret_e, ret_i], axis=-1)   # line 15, summed
            if cfg.adv_norm == "ml-agents":   # its ppo/trainer.py: the heads' mean (the
                adv = adv / 2                 # normalisation below undoes it: kept to mirror)
        if cfg.adv_norm == "ml-agents":   # over all of T_m, once (its on_policy_trainer.py)
            adv = (adv - adv.mean()) / (adv.std() + 1e-10)
        # Lines 17-20: E epochs of minibatches of B, maximising Eq. (6) with Adam
        data = {k: torch.as_tensor(x.reshape(T * num_envs, *x.shape[2:]), dtype=torch.float32,
                                   device=device) for k, x in dict(
            s_hat=batch["s_hat"], a=batch["a"], logp=batch["logp"], adv=adv, ret=ret).items()}
        updates = ppo_update(agent, opt, data, cfg, rng, clip_eps, ent_coef)
        global_step += T * num_envs
        yield dict(batch, m=m, M=M, global_step=global_step, lr=lr, state=state, r_i=r_i,
                   r_i_counted=r_i_counted, episodic_factor=episodic_factor, rnd_losses=rnd_losses,
                   r_i_hat=r_i_hat, r_e_hat=r_e_hat, r=r, adv=adv, ret=ret, updates=updates)


# =============================================================================================
# Beyond the paper: r_i's episodic count (--algo rnd_ppo_count; train(), lines 7-12)
# =============================================================================================

class EpisodicCount:
    """Beyond the paper: r_i's episodic factor (Config.episodic_cell), the count form of NGU's
    episodic novelty (Badia et al., 2020). Each env counts the decisions its AGV has ended in
    each square cell of side `cell` in the current episode (a pass through a 2 m cell is a few),
    and r_i on s_t+1 is divided by the square root of its cell's count so far. RND's novelty is
    lifelong: a place stays novel for many episodes. Within one episode the count makes the
    places it has already seen dull, so an episode that has not met its target is paid to go on
    to new ground. (The policy and V_i do not see the count, as NGU's recurrent agent sees its
    memory: r_i is no longer a function of s_t+1 alone.)"""

    def __init__(self, num_envs, side, cell):
        self.k, self.cell, self.half = max(1, math.ceil(side / cell)), cell, side / 2
        self.visits = np.zeros((num_envs, self.k ** 2), np.int32)

    def factor(self, pos, done):
        """1 / sqrt(n) for each s_t+1: pos (T, N, 2) its AGV's x and z, done (T, N) its episode
        ended there; n counts the visits to its cell in its episode, this one included."""
        ij = np.clip(((pos + self.half) / self.cell).astype(int), 0, self.k - 1)
        cells, envs, n = ij[..., 0] * self.k + ij[..., 1], np.arange(pos.shape[1]), np.empty(
            done.shape)
        for t in range(len(done)):
            self.visits[envs, cells[t]] += 1
            n[t] = self.visits[envs, cells[t]]
            self.visits[done[t]] = 0   # the env's next episode starts with no visits
        return 1.0 / np.sqrt(n)


# =============================================================================================
# Speed: line 5's policy mean in numpy (collect), the same policy as the torch actor's
# =============================================================================================

NUMPY_ACTS = {nn.Tanh: np.tanh, nn.ReLU: lambda x: np.maximum(x, 0.0)}


def numpy_actor(actor):
    """The actor's mean mu(s) as a numpy function of its weights as they are now: line 5 decides
    for num_envs states at a time, so few that torch's fixed cost per call would be most of the
    time. It is the same policy: the same weights and the same layers, float32 throughout, so
    mu differs from torch's only in the last bits of a float's rounding. It mirrors nn.Linear
    and the activations in NUMPY_ACTS, and refuses any other layer, so that the env is never
    driven by another policy than the one whose log-probs PPO takes."""
    steps = []
    for layer in actor:
        if isinstance(layer, nn.Linear):
            w, b = layer.weight.detach().cpu().numpy().T, layer.bias.detach().cpu().numpy()
            steps.append(lambda x, w=w, b=b: x @ w + b)
        elif type(layer) in NUMPY_ACTS:
            steps.append(NUMPY_ACTS[type(layer)])
        else:
            raise TypeError(f"numpy_actor cannot mirror a {type(layer).__name__} layer: add "
                            "it to NUMPY_ACTS, or decide in torch with agent.pi(s).sample()")

    def mu(x):
        for step in steps:
            x = step(x)
        return x
    return mu


# =============================================================================================
# Input checks: settings and scenes that cannot train are refused before anything runs
# =============================================================================================

def field_type(field):   # a Config field's annotation, a string under `from __future__`
    return {"int": int, "float": float, "str": str, "bool": bool}.get(field.type, field.type)


LIMITS = {**dict.fromkeys(("total_timesteps", "num_envs", "num_steps", "epochs", "batch_size",
                           "hidden", "layers", "rnd_hidden", "rnd_k"), (1, None)),
          "decision_period": (1, 100), "torch_threads": (1, 1024),
          **dict.fromkeys(("n_pre", "warmup_steps", "alpha", "beta", "lr", "rnd_lr", "ent_coef",
                           "vf_coef", "max_grad_norm", "clip_eps", "bound_coef", "r_i_window",
                           "std_max", "rnd_target_scale", "episodic_cell"), (0, None)),
          **dict.fromkeys(("gamma", "gamma_i", "gae_lambda"), (0, 1)), "seed": (0, 2 ** 63 - 1)}
MAX_BYTES = 4 * 2 ** 30   # a run whose networks and arrays would need more is refused
# every float setting must fit a float32: the networks are float32
FLOAT32_MAX, FLOAT32_TINY = float(np.finfo(np.float32).max), float(np.finfo(np.float32).tiny)


def bytes_needed(cfg):
    """What a run's networks (weights, gradients, Adam's moments, checkpoint copies) and one
    iteration's arrays take, roughly, computed from the settings before anything is built."""
    def mlp(*sizes):
        return sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:]))
    body = [cfg.hidden] * cfg.layers
    weights = mlp(OBS_DIM, *body, 2) + mlp(OBS_DIM, *body, 2) + 2 * mlp(
        OBS_DIM, cfg.rnd_hidden, cfg.rnd_hidden, cfg.rnd_k)
    activations = cfg.batch_size * (cfg.layers * cfg.hidden * 3 + 2 * cfg.rnd_hidden + cfg.rnd_k)
    per_decision = OBS_DIM * 48 + 512   # T_m's observations raw, normalised, as tensors
    return 4 * 8 * weights + 4 * 8 * activations + cfg.num_steps * cfg.num_envs * per_decision \
        + cfg.num_envs * 20_000   # an arena copy's bodies, shapes and rays


MODES = {"adv_norm": ("off", "minibatch", "ml-agents"), "lr_decay": ("off", "lr", "ml-agents")}
# What a saved false or true of these meant, before they had modes (run files of older versions)
OLD_MODES = {name: dict(zip((False, True), modes[:2])) for name, modes in MODES.items()}
CHOICES = dict(algo=ALGOS, value_heads=(1, 2), rnd_input=tuple(RND_INPUTS),
               device=("auto", "cpu", "cuda"), target_obs=TARGET_OBS, **MODES)


def validate(cfg, scene=None):
    """Refuse settings that cannot train, before anything is written, naming the valid choices.
    `scene`: the layout a resumed run trained on (its checkpoint's), which need not be in SCENES."""
    problems = []
    for field in dataclasses.fields(Config):   # each value of its field's type
        value, kind = getattr(cfg, field.name), field_type(field)
        allowed = (int, float) if kind is float else kind   # lr 1 is a float too
        if not isinstance(value, allowed) or isinstance(value, bool) != (kind is bool):
            problems.append(f"{field.name} must be of type {kind.__name__}, got {value!r}")
        elif kind is float and not math.isfinite(value):
            problems.append(f"{field.name} must be a finite number, got {value}")
        elif kind is float and (abs(value) > FLOAT32_MAX or 0 < abs(value) < FLOAT32_TINY):
            problems.append(f"{field.name} must fit a float32 (0, or 1.2e-38 to 3.4e38 in size), "
                            f"got {value:g}")
    if problems:
        raise ValueError("invalid settings:\n  " + "\n  ".join(problems))
    problems += [f"{name} must be at least {low}, got {value}" if high is None else
                 f"{name} must lie in [{low}, {'2^63-1' if name == 'seed' else high}], got {value}"
                 for name, (low, high) in LIMITS.items() for value in [getattr(cfg, name)]
                 if not low <= value <= (math.inf if high is None else high)]
    if not problems and bytes_needed(cfg) > MAX_BYTES:
        problems.append(f"these sizes (hidden {cfg.hidden} x {cfg.layers}, rnd_hidden "
                        f"{cfg.rnd_hidden}, rnd_k {cfg.rnd_k}, num_envs {cfg.num_envs} x "
                        f"num_steps {cfg.num_steps}, batch_size {cfg.batch_size}) would need "
                        f"about {bytes_needed(cfg) / 2 ** 30:,.0f} GiB; at most 4 GiB is allowed")
    problems += [f"unknown {name} {getattr(cfg, name)!r}; valid: {', '.join(map(str, valid))}"
                 for name, valid in CHOICES.items() if getattr(cfg, name) not in valid]
    if cfg.scene not in SCENES and (scene is None or scene.name != cfg.scene):
        problems.append(f"unknown scene {cfg.scene!r}; valid scenes: {', '.join(SCENES)}")
    else:
        try:
            check_scene(scene or SCENES[cfg.scene])
        except ValueError as e:   # a user's scene that makes no sense
            problems.append(str(e))
    if cfg.device == "cuda" and not torch.cuda.is_available():
        problems.append("device cuda was asked for, but torch sees no CUDA device")
    if cfg.algo == "rnd_ppo_count" and not cfg.episodic_cell:
        problems.append("rnd_ppo_count is RND-PPO with the episodic count: episodic_cell must "
                        "be at least 0.1 m (for the paper's RND-PPO, --algo rnd_ppo)")
    if 0 < cfg.episodic_cell < 0.1:   # a count per cell per env: 0.1 m in 40 m is 160,000
        problems.append(f"episodic_cell must be 0 (off) or at least 0.1 m, got {cfg.episodic_cell}")
    if cfg.adv_norm == "minibatch" and min(cfg.batch_size, cfg.num_envs * cfg.num_steps %
                                           cfg.batch_size or 2) < 2:
        problems.append(f"adv_norm minibatch divides by each minibatch's std, which a "
                        f"minibatch of one has not: batch_size {cfg.batch_size} cuts T_m's "
                        f"{cfg.num_envs * cfg.num_steps:,} decisions into such a one; give "
                        "another batch_size")
    if cfg.batch_size > cfg.num_envs * cfg.num_steps:
        problems.append(f"batch_size {cfg.batch_size} is larger than the rollout T_m "
                        f"(num_envs x num_steps = {cfg.num_envs * cfg.num_steps})")
    if cfg.total_timesteps <= cfg.warmup_steps:
        problems.append(f"total_timesteps {cfg.total_timesteps:,} leaves no training after the "
                        f"{cfg.warmup_steps:,} warm-up steps; give more")
    if problems:
        raise ValueError("invalid settings:\n  " + "\n  ".join(problems))
    return cfg


def check_scene(scene):
    """The scene, its coordinates as tuples (lists are welcome), if its sizes are finite and
    positive and its start and targets lie in the walls and off the shelves; else ValueError."""
    as_tuples = lambda x: tuple(map(as_tuples, x)) if isinstance(x, (list, tuple)) else x
    scene = dataclasses.replace(scene, **{k: as_tuples(getattr(scene, k)) for k in
                                          ("start", "targets", "shelves")})
    bad = lambda text: ValueError(f"scene {scene.name!r}: {text}")
    try:
        numbers = np.array([scene.side, scene.ray_length, *scene.start, *np.ravel(scene.targets),
                            *np.ravel(scene.shelves)], dtype=float)
    except (TypeError, ValueError):   # not numbers at all
        numbers = np.array([np.nan])
    if not np.isfinite(numbers).all():
        raise bad("sizes and coordinates must be finite numbers (no NaN or inf)")
    if not isinstance(scene.max_steps, int) or isinstance(scene.max_steps, bool):
        raise bad(f"max_steps must be an integer, got {scene.max_steps!r}")
    if scene.side <= 0 or scene.max_steps <= 0 or scene.ray_length <= 0 or not scene.targets:
        raise bad("side, max_steps and ray_length must be positive and there must be at least "
                  "one target spot")
    if scene.side > 1000 or scene.max_steps > MAX_EPISODE or len(scene.targets) > 100 or \
            len(scene.shelves) > 1000:
        raise bad(f"side must be at most 1000 m, max_steps at most {MAX_EPISODE:,}, and there "
                  "may be at most 100 target spots and 1000 shelves")
    half = scene.side / 2
    for x0, z0, x1, z1 in scene.shelves:
        if not (-half <= x0 < x1 <= half and -half <= z0 < z1 <= half):
            raise bad(f"shelf {(x0, z0, x1, z1)} must have x_min < x_max, z_min < z_max and lie "
                      f"inside +-{half}")
    for what, (x, z), r in [("start", scene.start, AGV_RADIUS)] + \
            [("target", t, TARGET_RADIUS) for t in scene.targets]:
        if abs(x) > half - r or abs(z) > half - r:
            raise bad(f"{what} {(x, z)} is not inside the walls")
        if any(box_distance((x, z), s) < r for s in scene.shelves):
            raise bad(f"{what} {(x, z)} overlaps a shelf")
    return scene


MAX_EPISODE = 100_000   # decisions: the paper's longest MaxStep is 4,000


@functools.cache   # once per layout: an arena is built many times
def warn_if_unreachable(scene, period=DECISION_PERIOD):
    """A warning for every target the AGV cannot touch from the start (cells of side / 200),
    and one if 4.8 is out of reach at this decision period: the routes are too long for it."""
    routes = route_decisions(scene, period)
    for target, route in zip(scene.targets, routes):
        if route == math.inf:
            warnings.warn(f"scene {scene.name!r}: the AGV cannot reach target {target} from "
                          "the start: the shelves leave no way wide enough", stacklevel=3)
    if math.inf not in routes and not in_reach(scene, period):
        warnings.warn(f"scene {scene.name!r}: at {period} physics steps per decision its routes "
                      f"take at least {np.mean(routes):.0f} decisions on average, more than the "
                      f"{solved_limit(scene)} that a return of {SOLVED_RETURN} allows: 4.8 is "
                      "out of reach", stacklevel=3)


def solved_limit(scene):   # the longest episode whose return, 5 - (length - 1) / MaxStep, is 4.8
    return math.floor((R_GOAL - SOLVED_RETURN) * scene.max_steps + 1 + 1e-9)


def route_decisions(scene, period=DECISION_PERIOD):
    """For each target, the fewest decisions from the start to touching it, at top speed on
    both axes (acceleration ignored: a little fewer than any policy needs); inf: no way."""
    return [m if m == math.inf else math.ceil(m / (TOP_SPEED * period * PHYSICS_DT) - 1e-9)
            for m in route_metres(scene)]


@functools.cache   # once per layout, like warn_if_unreachable: the flood fill is the same
def route_metres(scene):   # each target's shortest way from the start, in max(|dx|, |dz|)
    res = max(0.1, scene.side / 200)
    moves, (x, z) = reachable_cells(scene, res)
    near = [(moves >= 0) & (np.hypot(x - tx, z - tz) <= AGV_RADIUS + TARGET_RADIUS)
            for tx, tz in scene.targets]
    return tuple(moves[n].min() * res if n.any() else math.inf for n in near)


def in_reach(scene, period=DECISION_PERIOD):   # can a policy's mean route return 4.8 at all?
    return np.mean(route_decisions(scene, period)) <= solved_limit(scene)


def route_table(period=DECISION_PERIOD):
    """The README's table of the scenes: start, targets and MaxStep, and each target's shortest
    route at `period` beside the longest episode that still returns 4.8."""
    where = lambda points: ", ".join(f"({x:g}, {z:g})" for x, z in points)
    lines = [f"| scene | side (m) | start | target spot(s) | MaxStep | {SOLVED_RETURN} allows "
             f"episodes of at most | shortest route per target, at {period} physics steps per "
             "decision |", "| --- " * 7 + "|"]
    for k, scene in enumerate(SCENES.values()):
        unit = " decisions" * (k == 0)   # said once, in the first row
        routes = ", ".join(map(str, route_decisions(scene, period))) + unit
        lines.append(f"| {scene.name}{' (ours)' * (scene.name not in PAPER_STEPS)} | "
                     f"{scene.side:g} | {where([scene.start])} | {where(scene.targets)} | "
                     f"{scene.max_steps} | {solved_limit(scene)}{unit} | {routes}"
                     f"{'' if in_reach(scene, period) else f': {SOLVED_RETURN} out of reach'} |")
    return "\n".join(lines)


def reachable_cells(scene, res=0.1):
    """Where the AGV's centre can get to from the start, and in how few moves: a wave over a
    grid of cells of side `res` whose centres keep the AGV (and its contact skin) clear of
    every box. A move goes to any of the 8 neighbours, as a decision at full force on both
    axes goes as far along x as along z; a diagonal move only past two free cells, so no
    corner is cut. Returns (moves, centres): the fewest moves to each cell from the start's
    (-1: out of reach), and the cell centres as (2, n, n) x and z."""
    h = scene.side / 2
    c = np.arange(-h + res / 2, h, res)
    x, z = np.meshgrid(c, c, indexing="ij")
    free = np.ones_like(x, dtype=bool)
    for x0, z0, x1, z1 in scene.boxes:
        dx = np.maximum(np.maximum(x0 - x, 0), x - x1)
        dz = np.maximum(np.maximum(z0 - z, 0), z - z1)
        free &= np.hypot(dx, dz) > AGV_RADIUS + CONTACT_SKIN
    n = len(c)

    def shifted(padded, di, dj):   # out[i, j] = a[i - di, j - dj] of a = padded[1:-1, 1:-1]
        return padded[1 - di:1 - di + n, 1 - dj:1 - dj + n]
    pad = np.pad(free, 1)   # False beyond the grid
    steps = [(di, dj, shifted(pad, di, 0) & shifted(pad, 0, dj) & free)
             for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]
    moves, reach = np.full(x.shape, -1), np.zeros_like(free)
    reach[tuple(np.minimum(((np.array(scene.start) + h) / res).astype(int), n - 1))] = True
    for k in range(n * n):   # grow by one move, until nothing new is reached
        moves[reach & (moves < 0)] = k
        grown, pad = reach.copy(), np.pad(reach, 1)
        for di, dj, allowed in steps:
            grown |= shifted(pad, di, dj) & allowed
        if (grown == reach).all():
            break
        reach = grown
    return moves, np.stack([x, z])


def box_distance(point, box):   # from a point (x, z) to an axis-aligned box (0 inside it)
    dx = max(box[0] - point[0], 0.0, point[0] - box[2])
    dz = max(box[1] - point[1], 0.0, point[1] - box[3])
    return math.hypot(dx, dz)


# =============================================================================================
# Run files: config.json, metrics.csv, checkpoints, resume, signals (run())
# =============================================================================================
# Just shuttling the bookkeeping away from train(), as nanoGPT does.

METRICS = ("global_step", "wall_s", "sps", "return_mean", "ep_len_mean", "success_rate", "episodes",
           "r_i_mean", "policy_loss", "value_loss", "rnd_loss", "entropy", "approx_kl", "lr",
           # the diagnosis of a run (figures/research.md, How a run fails): the share of sampled
           # action values the env clips, the policy's mean |mu| and std, what each reward
           # normaliser divides by, the iteration's largest |r_e_hat| and |r_i_hat|, and the
           # critic's explained variance on T_m (1: perfect; 0: no better than the mean)
           "clip_frac", "mu_abs", "std", "r_e_scale", "r_i_scale", "r_e_hat_max", "r_i_hat_max",
           "explained_var")
SNAPSHOTS = (25, 50, 75)  # percent of training at which a copy of model.pt is kept
CHECKPOINT_EVERY = 50     # iterations between two writes of model.pt (also at the end)
PARTS = ("agent", "rnd", "opt", "rnd_opt", "obs_norm", "r_e_norm", "r_i_norm")   # of state
RUN_FILES = ("config.json", "metrics.csv", "model.pt", "model_*pct.pt", "model_step*.pt",
             "curves.png", "eval.json", "resumes.json", "trajectories.png", "episode.gif")
# resumes.json: {"resumed_at": [step, ...]}, the step of each resume; the last two: --eval's
LOCK = "run.lock"   # held by the one process that writes the directory (RunFiles.take_lock)


def own_file(name):
    """Is `name` a file that a run writes (RUN_FILES, run.lock), or one's temporary copy while
    it is written, <file>.<pid>.tmp (write_atomic; the GIF's <file>.<pid>.tmp.gif)?"""
    parts = name.split(".")
    if parts[-1:] == ["tmp"] or parts[-2:] == ["tmp", "gif"]:
        cut = len(parts) - (1 if parts[-1] == "tmp" else 2)
        if cut >= 2 and parts[cut - 1].isdigit():
            name = ".".join(parts[:cut - 1])
    return name == LOCK or any(fnmatch.fnmatchcase(name, p) for p in RUN_FILES)


def resumed_at(out):   # the steps at which the run in `out` was resumed (resumes.json)
    with contextlib.suppress(OSError, RunError):
        steps = read_json(os.path.join(out, "resumes.json")).get("resumed_at", [])
        if isinstance(steps, list) and all(isinstance(x, int) for x in steps):
            return steps
    return []


def step_of(path):   # a checkpoint's step, -1 if it cannot be read
    with contextlib.suppress(RunError):
        return load_checkpoint(path)["global_step"]
    return -1


def folder_problem(out, cfg=None):
    """None if `out` may hold a run: missing, empty, or only a run's own files (own_file) with
    a run's config.json (with cfg given: one of cfg's settings); else a sentence naming what
    is there, for a refusal."""
    if not os.path.isdir(out):
        return None if not os.path.exists(out) else f"{out} is a file"
    names = sorted(os.listdir(out))
    others = [n for n in names if not own_file(n)]
    folders = [n for n in names if own_file(n) and not os.path.isfile(os.path.join(out, n))]
    if folders:
        return f"{os.path.join(out, folders[0])} is not a file; move it out of the way"
    if others:
        return (f"{out} holds what no run writes ({', '.join(others[:4])}"
                f"{', ...' if len(others) > 4 else ''}): a run takes only an empty folder or "
                "its own")
    config = os.path.join(out, "config.json")
    if not os.path.exists(config):
        return None
    try:
        data = read_json(config)
        if not {"scene", "algo", "seed"} <= set(data):
            raise TypeError("it names no scene, algo and seed")
        saved = Config(**as_today(data))
    except (RunError, TypeError) as e:
        return f"{config} is not a run's settings ({first_line(e)}): move it away"
    differ = [f"{f.name} {getattr(saved, f.name)!r}, not {getattr(cfg, f.name)!r}"
              for f in dataclasses.fields(Config) if cfg is not None and getattr(saved, f.name)
              != getattr(cfg, f.name) and f.name not in FREE_SETTINGS - {"total_timesteps"}]
    return differ and f"{out} holds a run with other settings: {', '.join(differ)}" or None


class RunError(Exception):
    """A fault in a file or a place that the user can mend; main() prints it on one line."""


class Interrupted(KeyboardInterrupt):
    """A signal stopped a run after saving it; main() exits with 128 + its number."""

    def __init__(self, message, signum=signal.SIGINT):
        super().__init__(message)
        self.signum = signum


def run(cfg, resume=None, overwrite=False, quiet=False):
    """Trains cfg with train() (Algorithm 1) and keeps its records in the run directory, which
    it returns. `resume`: a model.pt whose run goes on, in its own directory; a new run refuses
    a directory that holds a run, unless `overwrite`. A signal finishes the iteration, saves and
    raises Interrupted, which says how to continue; a NaN loss raises FloatingPointError after
    saving the last good iteration; a bad file or place raises RunError. Nothing but the lock
    is written before every setting and file has been checked, and a checkpoint is read only
    under the lock: a second process cannot go on from a step the first has moved past."""
    if resume:   # a bad checkpoint is refused before anything is written, then read again
        validate(cfg, scene_from_dict(load_checkpoint(resume, fit=True)["scene"]))
        # it goes on where model.pt really lies, through any link (no link makes one run write
        where = os.path.dirname(os.path.realpath(resume))   # into another run's files)
        if cfg.out and os.path.realpath(cfg.out) != where:
            raise ValueError(f"--resume goes on in {where!r}, where its model.pt lies; "
                             f"drop --out {cfg.out!r}")
        cfg = dataclasses.replace(cfg, out=where)
    else:
        validate(cfg)
        problem = folder_problem(run_dir(cfg))   # refused before the lock is written, too
        if problem:
            raise RunError(problem)
    files = RunFiles(cfg, quiet)
    with deferred_signals(files.stop), files:   # leaving saves model.pt, unlocks the directory
        files.take_lock()
        start = load_checkpoint(resume, fit=True) if resume else None
        if start:
            validate(cfg, scene_from_dict(start["scene"]))
        files.start(resume, start, overwrite)
        for record in train(cfg, start):
            files.log(record)
            if files.stop["now"]:   # a first Ctrl-C or SIGTERM: stop after this iteration
                break
    if files.stop["now"] and files.step < cfg.total_timesteps:
        raise Interrupted(files.how_to_continue(), files.stop["now"])
    return files.out


def metrics_of(record, cfg):
    """The metrics.csv columns of one iteration's record, but for the episode statistics."""
    state, last = record["state"], record["updates"][-1][-1]
    kls = [((r.exp() - 1) - r).mean().item()   # approximate KL (joschu.net/blog/kl-approx.html)
           for r in (s["logp"] - s["logp_old"] for s in record["updates"][-1])]
    return dict(
        r_i_mean=float((record["r_i"] if record["r_i_counted"] is None else
                        record["r_i_counted"]).mean()), policy_loss=last["policy_loss"].item(),
        value_loss=last["value_loss"].item(), rnd_loss=record["rnd_losses"][-1].item()
        if record["rnd_losses"] else math.nan, entropy=last["entropy"].item(),
        approx_kl=float(np.mean(kls)), lr=record["lr"], std=record["std"].mean().item(),
        clip_frac=float((np.abs(record["a"]) > 1).mean()), mu_abs=record["mu"].abs().mean().item(),
        r_e_scale=float(state["r_e_norm"].scale) if cfg.norm_r_e else 1.0,
        r_i_scale=float(state["r_i_norm"].scale) if cfg.algo in RND_ALGOS else math.nan,
        r_e_hat_max=float(np.abs(record["r_e_hat"]).max()),
        r_i_hat_max=float(np.abs(record["r_i_hat"]).max()),
        explained_var=explained_variance(record["ret"].sum(-1), record["v"].sum(-1)))


def explained_variance(ret, v):   # 1: a perfect critic; 0: no better than the mean
    return float(1 - np.var(ret - v) / max(np.var(ret), 1e-12))


class RunFiles(contextlib.AbstractContextManager):
    """Everything run() writes, in run_dir(cfg): config.json at the start, a metrics.csv row
    per iteration, model.pt every CHECKPOINT_EVERY iterations and on leaving the `with` block
    (the end, a signal, a NaN), model_25pct.pt ... at 25 % ... of training, curves.png."""

    def __init__(self, cfg, quiet):
        self.cfg, self.quiet, self.out = cfg, quiet, run_dir(cfg)
        self.metrics, self.columns = os.path.join(self.out, "metrics.csv"), METRICS
        self.t0, self.wall0, self.step0, self.step = time.perf_counter(), 0.0, 0, 0
        self.rows, self.last_good = [], None   # last_good: the last finished iteration's state
        self.episodes = collections.deque(maxlen=EPISODE_WINDOW)   # (return, length, reached)
        self.settings, self.lock, self.stop = None, None, {"now": 0, "saving": False}
        self.terminal = not quiet and sys.stdout.isatty()   # one progress line, refreshed

    def start(self, resume, ckpt, overwrite):
        """Under take_lock's lock: check, then write config.json and metrics.csv. A fresh run
        refuses a directory that holds a run (unless `overwrite`: then it removes RUN_FILES)."""
        model, config = snapshot_path(self.out, 100), os.path.join(self.out, "config.json")
        for path in (self.metrics, config):
            if os.path.exists(path) and not os.path.isfile(path):
                raise RunError(f"{path} is not a file; move it out of the way")
        problem = folder_problem(self.out) if resume is None else None
        if problem:   # only a run writes a run folder, and only its own files
            raise RunError(problem)
        held = [] if overwrite and resume is None else read_metrics(self.metrics)
        saved = [] if resume or overwrite else glob.glob(os.path.join(glob.escape(self.out),
                                                                     "model*.pt"))
        if resume is None and (held or saved) and not overwrite:
            latest = model if os.path.exists(model) else max(saved, key=step_of, default=None)
            raise RunError(f"{self.out} already holds a run; " + (
                f"continue it with --resume {shlex.quote(latest)} (--overwrite would delete it)"
                if latest else "it has no checkpoint to continue from: --overwrite starts it "
                "again"))
        scene = scene_from_dict(ckpt["scene"]) if ckpt else get_scene(self.cfg.scene)
        # in a dynamic scene, each target spot's success rate in the same window (which target a
        # run misses, and since when)
        self.columns = METRICS + tuple(f"success_spot{k}" for k in range(len(scene.targets))
                                       if len(scene.targets) > 1)
        self.settings = dict(config=dataclasses.asdict(self.cfg), scene=json.loads(json.dumps(
            dataclasses.asdict(scene))))   # the scene's tuples as lists
        if ckpt is not None:
            self.step = self.step0 = ckpt["global_step"]
            self.check_own_run(resume, ckpt, held, config)
            # a resume goes on with new episodes (the arena's are not in a checkpoint): say so
            steps = [s for s in resumed_at(self.out) if s < self.step0] + [self.step0]
            write_atomic(os.path.join(self.out, "resumes.json"), lambda f: f.write(
                json.dumps({"resumed_at": steps}).encode()))
        # eval.json rates a model that now trains on; --overwrite removes the old run's files
        for name in os.listdir(self.out):
            if name == "eval.json" or overwrite and resume is None and own_file(name) and \
                    name != LOCK:
                os.remove(os.path.join(self.out, name))
        write_atomic(config, lambda f: f.write(json.dumps(dataclasses.asdict(self.cfg),
                                                          indent=2).encode()))
        if ckpt is not None:
            self.wall0 = ckpt["wall_s"]
            self.rows = [r for r in held if r["global_step"] <= self.step0]
            self.episodes.extend(map(tuple, ckpt["episodes"]))
            if ckpt["config"]["total_timesteps"] != self.cfg.total_timesteps:
                self.new_length(ckpt["config"]["total_timesteps"])
        write_atomic(self.metrics, lambda f: f.write("".join(
            metrics_line(row, self.columns) for row in [None] + self.rows).encode()))

    def take_lock(self):
        """One writer per run directory: a lock on run.lock, which the system releases when the
        process ends, however it ends (so a killed run's lock blocks no one)."""
        if os.path.exists(self.out) and not os.path.isdir(self.out):
            raise RunError(f"the run directory {self.out!r} is a file")
        try:
            os.makedirs(self.out, exist_ok=True)
            self.lock = open(os.path.join(self.out, LOCK), "a+")
        except OSError as e:
            raise RunError(f"cannot make the run directory {self.out!r} or write in it: "
                           f"{e.strerror}") from None
        try:   # for this process alone, or OSError if another holds it
            fcntl.flock(self.lock, fcntl.LOCK_EX | fcntl.LOCK_NB) if fcntl else warnings.warn(
                "no file lock on this platform: do not run two processes on one run directory")
        except OSError:
            other = "?"
            with contextlib.suppress(OSError):   # Windows: the locked byte cannot be read
                self.lock.seek(0)
                other = self.lock.read().strip() or "?"
            self.lock = self.lock.close()
            raise RunError(f"{self.out} is being written by another process (pid {other}); "
                           "wait for it to end, or stop it") from None
        self.lock.truncate(0)
        print(os.getpid(), end="", file=self.lock, flush=True)

    def check_own_run(self, resume, ckpt, held, config):
        """A checkpoint goes on only in its own run (own_run_problem), and only short of
        total_timesteps, with the settings it trained with."""
        on_disk = read_config(config) if os.path.isfile(config) else ckpt["config"]
        mine = dataclasses.asdict(self.cfg)
        differ = sorted(k for k in mine if k not in FREE_SETTINGS and mine[k] !=
                        ckpt["config"].get(k))
        problem = own_run_problem(self.out, resume, ckpt, held, on_disk) or (
            differ and f"trained with other settings than these: {', '.join(differ)}") or (
            self.step0 >= self.cfg.total_timesteps and f"is at step {self.step0:,}, at or past "
            f"total_timesteps {self.cfg.total_timesteps:,}; give a larger --total-timesteps")
        if problem:
            raise RunError(f"{resume} {problem}")

    def new_length(self, old_total):
        """A resumed run with a new total_timesteps goes on as if planned that long: --lr-decay
        follows the new schedule, snapshots come at 25 % ... of it, the old ones are renamed."""
        for pct in SNAPSHOTS:
            path = snapshot_path(self.out, pct)
            if os.path.exists(path):
                step = load_checkpoint(path)["global_step"]
                os.replace(path, os.path.join(self.out, f"model_step{step}.pt"))
        if not self.quiet:
            say(f"changing the run's length from {old_total:,} to {self.cfg.total_timesteps:,}"
                " steps: the old snapshots are now model_step<step>.pt" + (
                    f"; the learning rate is {schedule(self.cfg, self.step0)[0]:.3g} now"
                    if self.cfg.lr_decay != "off" else ""))

    def log(self, record):
        """One iteration done: a metrics row, a progress line, checkpoints when due."""
        global_step, total = record["global_step"], self.cfg.total_timesteps
        # a NaN or inf in a loss of the iteration stops training, named by its first step
        first = global_step - self.cfg.num_envs * self.cfg.num_steps
        steps = [s for epoch in record["updates"] for s in epoch]
        for name, losses in (("RND loss", record["rnd_losses"]),
                             ("policy loss", [s["policy_loss"] for s in steps]),
                             ("value loss", [s["value_loss"] for s in steps])):
            for loss in losses:
                if not math.isfinite(loss.item()):
                    raise FloatingPointError(f"{name} is {loss.item()} at step {first:,}; "
                                             "training stopped.")
        self.episodes.extend(record["episodes"])
        elapsed = time.perf_counter() - self.t0
        ep = np.array(self.episodes, dtype=float).reshape(-1, 4)
        mean = lambda k, rows=slice(None): ep[rows, k].mean() if len(ep[rows]) else math.nan
        row = dict(global_step=global_step, wall_s=self.wall0 + elapsed,
                   sps=(global_step - self.step0) / elapsed, return_mean=mean(0),
                   ep_len_mean=mean(1), success_rate=mean(2), episodes=len(ep),
                   **metrics_of(record, self.cfg), **{   # a dynamic scene's targets one by one
                       col: mean(2, ep[:, 3] == k)
                       for k, col in enumerate(self.columns[len(METRICS):])})
        before, self.step = self.step, global_step
        self.rows.append(row)
        try:
            with open(self.metrics, "ab", buffering=0) as f:
                size = f.seek(0, os.SEEK_END)
                try:
                    f.write(metrics_line(row, self.columns).encode())
                except OSError:   # a full disk mid-row: no half row is left behind
                    with contextlib.suppress(OSError):
                        os.ftruncate(f.fileno(), size)
                    raise
        except OSError as e:
            raise RunError(f"cannot write {self.metrics}: " + ("no space left on the device"
                           if e.errno == errno.ENOSPC else str(e.strerror or e))) from None
        self.last_good = self.checkpoint(record["state"], global_step, row["wall_s"])
        if len(self.rows) % CHECKPOINT_EVERY == 0:
            self.save(snapshot_path(self.out, 100))
        for pct in SNAPSHOTS:   # model_25pct.pt, ...: the policy part-way, for Figs. 5-6
            if before < pct / 100 * total <= global_step:
                self.save(snapshot_path(self.out, pct))
        if self.terminal or not self.quiet and (len(self.rows) % 2 == 0 or global_step >= total):
            say(("\r" if self.terminal else "") + progress_line(row, total) + (
                    "\033[K" if self.terminal else ""),   # the rest of a longer line cleared
                end="" if self.terminal and global_step < total else "\n")

    def checkpoint(self, state, global_step, wall_s):
        """model.pt's content, as a copy that training will not change: only tensors, numbers,
        strings, lists and dicts (weights_only), the parts' tensors cloned."""
        return dict({name: cloned(state_of(state[name])) for name in PARTS},
                    global_step=global_step, wall_s=wall_s, episodes=list(map(list, self.episodes)),
                    rng=state["rng"].bit_generator.state, torch_rng=torch.get_rng_state(),
                    arena_rng=state["arena"].rng.bit_generator.state, **self.settings)

    def save(self, path):
        buffer = io.BytesIO()   # torch.save on a full disk says "unexpected pos"; f.write says
        torch.save(self.last_good, buffer)   # "no space left", and write_atomic passes that on
        write_atomic(path, lambda f: f.write(buffer.getbuffer()))

    def how_to_continue(self):
        if self.last_good is None:
            return f"no iteration had finished; nothing was saved in {self.out}"
        model = snapshot_path(self.out, 100)
        return (f"{model} holds step {self.last_good['global_step']:,}; continue with: "
                f"python rnd_ppo_agv.py --resume {shlex.quote(model)}")

    def __exit__(self, kind, error, traceback):
        """Leaving run()'s loop, whatever happened: the last finished iteration saved, with its
        curves (a signal meanwhile is held until they are written), and the directory unlocked."""
        self.stop["saving"] = True
        if self.lock is not None:   # else nothing of this run was locked: nothing to save
            try:   # the save first: nothing that may fail (printing) comes before it
                if self.last_good is not None:
                    self.save(snapshot_path(self.out, 100))
                if self.rows:
                    plot_curves(self.rows, os.path.join(self.out, "curves.png"),
                                f"{self.cfg.scene}, {self.cfg.algo}, seed {self.cfg.seed}")
            except RunError as e:
                if kind is None:
                    raise
                raise RunError(f"{error or kind.__name__}; then {e}") from None
            finally:
                self.lock.close()   # releases the lock
            if self.terminal and self.rows and self.step < self.cfg.total_timesteps:
                say()   # end the refreshed progress line
        if kind is FloatingPointError:   # say what model.pt now holds
            raise FloatingPointError(f"{error} " + (
                f"model.pt holds the last good iteration, step {self.last_good['global_step']:,}."
                if self.last_good else "No iteration had finished; no model.pt was written.")
            ) from None
        if kind is not None and issubclass(kind, KeyboardInterrupt):   # a second signal
            raise Interrupted(self.how_to_continue(), self.stop["now"] or signal.SIGINT) from None


FREE_SETTINGS = {"total_timesteps", "device", "torch_threads", "out"}   # a resume may change


def own_run_problem(out, model, ckpt, rows, on_disk):
    """Why the checkpoint ckpt (read from `model`) is not the run of the directory `out`, or
    None: its settings must be those of config.json (`on_disk`) but where and how long it runs,
    its step a row of metrics.csv (`rows`), and not behind the directory's own model.pt. The
    one check of --resume and of the study's reuse."""
    own = snapshot_path(out, 100)
    differ = sorted(k for k in set(on_disk) | set(ckpt["config"]) if k not in FREE_SETTINGS
                    and on_disk.get(k) != ckpt["config"].get(k))
    ahead = load_checkpoint(own)["global_step"] if os.path.exists(own) and \
        not os.path.samefile(model, own) else 0
    step = ckpt["global_step"]
    if differ:
        return (f"is not the run of {os.path.join(out, 'config.json')}: they differ in "
                f"{', '.join(differ)}; resume it in a directory of its own")
    if not rows:
        return f"has no metrics.csv rows beside it in {out}: it is not that directory's run"
    if step > rows[-1]["global_step"]:   # its rows cut short: a crash, a copy, a full disk
        return (f"is at step {step:,}, but {os.path.join(out, 'metrics.csv')} ends at step "
                f"{rows[-1]['global_step']:,}: the file lost its last rows; restore it, or "
                "resume a snapshot at or before that step")
    if step not in [r["global_step"] for r in rows]:
        return (f"is at step {step:,}, a step that {os.path.join(out, 'metrics.csv')} never "
                "logged: it is not this directory's run")
    if ahead > step:
        return (f"is at step {step:,}, but its run went on to step {ahead:,} ({own}): "
                "resuming would drop what came after; copy it into a new directory to branch "
                "off there")


def state_of(part):
    """A part of train()'s state as tensors and numbers (a state_dict, a normaliser's stats)."""
    if hasattr(part, "var"):   # a RunningMeanStd
        return {"mean": torch.as_tensor(part.mean), "var": torch.as_tensor(part.var),
                "count": float(part.count)}
    if hasattr(part, "rms"):   # a RewardNormaliser
        return {"ret": torch.as_tensor(part.ret), "rms": state_of(part.rms)}
    if isinstance(part, torch.optim.Optimizer):   # its betas a list: plain types only
        state = part.state_dict()
        return dict(state, param_groups=[dict(g, betas=list(g["betas"]))
                                         for g in state["param_groups"]])
    return part.state_dict()


def load_state(part, state):
    """The inverse of state_of(part): a ValueError if the state does not fit."""
    if hasattr(part, "var"):
        if state["mean"].shape != part.mean.shape or state["var"].shape != part.mean.shape:
            raise ValueError(f"shape {tuple(state['mean'].shape)}, not {part.mean.shape}")
        part.mean, part.var = state["mean"].numpy(), state["var"].numpy()
        part.count, part._std = float(state["count"]), None
    elif hasattr(part, "rms"):
        if state["ret"].shape != part.ret.shape:
            raise ValueError(f"{tuple(state['ret'].shape)} returns, not {part.ret.shape}")
        part.ret = state["ret"].numpy()
        load_state(part.rms, state["rms"])
    else:
        if isinstance(part, torch.optim.Optimizer):
            params, moments = part.param_groups[0]["params"], state["state"].values()
            if len(moments) not in (0, len(params)) or any(m[k].shape != p.shape for m, p in zip(
                    moments, params) for k in ("exp_avg", "exp_avg_sq")):
                raise ValueError("its moments have other shapes than the parameters")
        part.load_state_dict(state)


def restore(state, ckpt):
    """train()'s state as the checkpoint `ckpt` holds it; returns its step."""
    for name in PARTS:
        load_state(state[name], ckpt[name])
    state["rng"].bit_generator.state = ckpt["rng"]
    state["arena"].rng.bit_generator.state = ckpt["arena_rng"]
    torch.set_rng_state(ckpt["torch_rng"])
    return ckpt["global_step"]


def run_dir(cfg):
    return cfg.out or os.path.join("runs", f"{cfg.scene}__{cfg.algo}__s{cfg.seed}")


def snapshot_path(out, pct):   # the checkpoint after pct % of training (100: model.pt)
    return os.path.join(out, "model.pt" if pct == 100 else f"model_{pct}pct.pt")


def cloned(x):   # a state_dict's copy: tensors cloned (copy.deepcopy is ten times slower)
    if isinstance(x, dict):
        return {k: cloned(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(map(cloned, x))
    return x.clone() if isinstance(x, torch.Tensor) else x


def write_atomic(path, write):
    """Write a file through `write(f)` into a temporary file named after the process, then
    rename it over `path`: a crash, a signal or a full disk mid-write leaves the previous
    complete file and no .tmp. Through a symbolic link, the link stays and its file changes."""
    path = os.path.realpath(path)
    tmp = f"{path}.{os.getpid()}.tmp"
    try:
        with open(tmp, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        if not isinstance(e, OSError):
            raise
        kept = "; the previous file is kept" if os.path.exists(path) else ""
        raise RunError(f"cannot write {path}: " + ("no space left on the device" if
                       e.errno == errno.ENOSPC else str(e.strerror or e)) + kept) from None


# Settings that came after the first model.pt files, with the value that reproduces a run from
# before them: a saved config without one resumes and evaluates as it trained.
SINCE = {"episodic_cell": 0.0, "decision_period": 5}


def as_today(saved):   # a saved config as this version reads it: SINCE, and OLD_MODES' modes
    return {**SINCE, **saved, **{k: OLD_MODES[k][v] for k, v in saved.items()
                                 if k in OLD_MODES and isinstance(v, bool)}}


CHECKPOINT_KEYS = dict(config=dict, scene=dict, global_step=int, wall_s=(int, float),
                       episodes=list, rng=dict, arena_rng=dict, torch_rng=torch.Tensor,
                       **dict.fromkeys(PARTS, dict))


def load_checkpoint(path, device="cpu", fit=False):
    """A model.pt as a dict, loaded with weights_only (it may come from someone else) and
    checked, its values too: a missing, foreign or damaged file is one RunError that says
    which. `fit`: every part must fit its settings, as train() builds them (to resume)."""
    if not os.path.isfile(path):
        raise RunError(f"no checkpoint at {path!r} (expected a run's model.pt)")
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:   # empty, text, cut short, or a pickle that weights_only refuses
        why = first_line(e) if not isinstance(e, KeyError) else "not a torch file"   # text
        raise RunError(f"{path} is not a model.pt of this program ({why})") from None
    missing = [k for k in CHECKPOINT_KEYS if k not in ckpt] if isinstance(ckpt, dict) else \
        ["all (it holds a " + type(ckpt).__name__ + ")"]
    if missing:
        raise RunError(f"{path} is not a model.pt of this program: it lacks {', '.join(missing)}")
    for key, kind in CHECKPOINT_KEYS.items():
        if not isinstance(ckpt[key], kind) or isinstance(ckpt[key], bool):
            raise RunError(f"{path} is damaged: its {key} is a {type(ckpt[key]).__name__}")
    unknown = set(ckpt["config"]) - {f.name for f in dataclasses.fields(Config)}
    if unknown:
        raise RunError(f"{path} has settings this program does not know: "
                       f"{', '.join(sorted(unknown))}")
    ckpt["config"] = as_today(ckpt["config"])
    try:   # the device it trained on need not be this machine's: run() takes its own
        cfg = validate(Config(**{**ckpt["config"], "device": "auto"}),
                       scene_from_dict(ckpt["scene"]))
        if ckpt["global_step"] < 0 or not all(isinstance(e, list) and len(e) == 4 and all(
                isinstance(x, (int, float)) for x in e) for e in ckpt["episodes"]):
            raise ValueError("its step or its episodes are not what training writes")
        for key in ("rng", "arena_rng"):   # states that numpy's generator takes
            np.random.default_rng().bit_generator.state = ckpt[key]
        torch.Generator().set_state(ckpt["torch_rng"])
    except (TypeError, ValueError, KeyError, RuntimeError) as e:
        raise RunError(f"{path} holds a layout, settings or states that are not valid "
                       f"({' '.join(str(e).split())[:300]})") from None
    for part in ("agent", "rnd"):
        if not all(isinstance(x, torch.Tensor) and bool(torch.isfinite(x).all())
                   for x in ckpt[part].values()):
            raise RunError(f"{path} holds NaN, inf or no tensor in its {part}'s weights: it is "
                           "no model to evaluate or resume")
    if fit:
        if any("m" in ckpt[name] for name in ("opt", "rnd_opt")):   # before torch.optim.Adam
            raise RunError(f"{path} was written by an older version of rnd_ppo_agv.py (its Adam "
                           "state is that version's own): evaluate it here, resume it there")
        agent, rnd = make_networks(cfg)
        for name, part in dict(agent=agent, rnd=rnd, opt=torch.optim.Adam(agent.parameters()),
                               rnd_opt=torch.optim.Adam(rnd.f_hat.parameters()),
                               obs_norm=RunningMeanStd(OBS_DIM),
                               r_e_norm=RewardNormaliser(cfg.num_envs, 0.0),
                               r_i_norm=RewardNormaliser(cfg.num_envs, 0.0)).items():
            load_part(part, ckpt, name, path)
    return ckpt


def load_part(part, ckpt, name, path):
    """load_state(part, ckpt[name]), refused on one line if it does not fit."""
    try:
        load_state(part, ckpt[name])
    except (RuntimeError, KeyError, TypeError, ValueError, AttributeError) as e:
        raise RunError(f"{path}: its {name} does not fit its settings ({first_line(e)})") from None


def first_line(error):   # the gist of an error message: its first sentence
    return (str(error).strip().splitlines() or [type(error).__name__])[0].split(". ")[0]


def metrics_line(row, columns=METRICS):
    """One line of metrics.csv; None gives the header."""
    return ",".join(columns if row is None else (  # steps and counts exact: 1002048, not 1e6
        str(row[k]) if isinstance(row[k], int) else f"{row[k]:.6g}" for k in columns)) + "\n"


def read_metrics(path):
    """metrics.csv as a list of dicts of numbers, steps and counts exact ints ([] if there is no
    such file). What follows the last newline, a row cut short by a crash, is left out. A
    damaged file is a RunError that names it."""
    if not os.path.isfile(path):
        return []
    number = lambda x: int(x) if x.lstrip("-").isdigit() else float(x)
    try:
        with open(path) as f:
            header, *lines, _ = f.read().split("\n")
        names = header.split(",")
        if names[:len(METRICS)] != list(METRICS) or any(
                not name.startswith("success_spot") for name in names[len(METRICS):]):
            raise ValueError("its header is not the one this program writes")
        return [dict(zip(names, map(number, line.split(",")), strict=True)) for line in lines]
    except (ValueError, UnicodeDecodeError) as e:
        raise RunError(f"{path} is damaged ({first_line(e)}); move it away, or start the run "
                       "again with --overwrite") from None


def read_json(path):
    """A JSON file of settings as a dict; a damaged one is a RunError that names it."""
    try:
        with open(path) as f:
            data = json.load(f)
        if not isinstance(data, dict):
            raise ValueError("it holds no settings")
    except (ValueError, UnicodeDecodeError) as e:
        raise RunError(f"{path} is damaged ({first_line(e)}); move it away") from None
    return data


def read_config(path):   # a run's config.json, as this version reads it (as_today)
    return as_today(read_json(path))


def solved_at(rows, threshold=SOLVED_RETURN):
    """(step, wall seconds) of the first iteration whose mean return over the last 100 finished
    episodes reached `threshold`, or None."""
    return next(((r["global_step"], r["wall_s"]) for r in rows if r["episodes"] >= EPISODE_WINDOW
                 and r["return_mean"] >= threshold), None)


# The signals that stop a run, saving: SIGHUP (a dropped terminal) where the platform has it
STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP")
                     if hasattr(signal, name))


def say(*args, file=None, **kw):
    """print(), but a terminal that has gone (a dropped ssh session gives EIO) or a closed pipe
    silences the rest of the output instead of raising: nothing printed can cost a save."""
    name = "stderr" if file is sys.stderr else "stdout"
    try:
        print(*args, file=getattr(sys, name), flush=True, **kw)
    except (OSError, ValueError):
        with contextlib.suppress(OSError):
            setattr(sys, name, open(os.devnull, "w"))


@contextlib.contextmanager
def deferred_signals(flag):
    """Inside, a first Ctrl-C, SIGTERM or SIGHUP only sets flag["now"] to its number, so that
    training finishes its iteration and saves; a second one stops the iteration at once (the
    last finished one is saved). While flag["saving"], a signal is held until the save ends,
    never dropped: a run that has finished then ends as usual, any other stops as after a
    first signal. Outside the main thread (where no signal arrives) it installs nothing."""
    def handler(signum, frame):
        if flag["saving"]:   # the save ends first; run() then acts on it
            flag["now"] = flag["now"] or signum
            return
        if flag["now"]:
            raise KeyboardInterrupt
        flag["now"] = signum
        say(f"\n{signal.Signals(signum).name}: finishing this iteration and saving (again: "
            "stop now, keep the last finished one)", file=sys.stderr)

    main = threading.current_thread() is threading.main_thread()
    previous = {s: signal.signal(s, handler) for s in STOP_SIGNALS if main and (
        s == signal.SIGINT or signal.getsignal(s) is not signal.SIG_IGN)}   # nohup: ignored
    try:
        yield flag
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def progress_line(row, total):
    eta = max(total - row["global_step"], 0) / max(row["sps"], 1e-9)
    line = f"step {row['global_step']:>10,}/{total:,} | {row['sps']:6,.0f} SPS | "
    if row["episodes"] == 0:
        return line + f"no episode finished yet | ETA {eta:4.0f} s"
    return line + (f"last {row['episodes']:3d} episodes: return {row['return_mean']:5.2f}, "
                   f"length {row['ep_len_mean']:5.0f}, success {row['success_rate']:4.0%} | "
                   f"clipped {row['clip_frac']:4.0%} | ETA {eta:4.0f} s")


# =============================================================================================
# Evaluation and figures: the deterministic policy, the paper's Figs. 1 and 3-8
# =============================================================================================

def load_policy(path):
    """A trained model.pt: (config, scene, actor-critic, RND, observation normaliser). Torch
    runs on the model's thread count (1 by default), as training did."""
    ckpt = load_checkpoint(path)
    cfg = Config(**ckpt["config"])
    torch.set_num_threads(cfg.torch_threads)
    (agent, rnd), obs_norm = make_networks(cfg), RunningMeanStd(OBS_DIM)
    for name, part in dict(agent=agent, rnd=rnd, obs_norm=obs_norm).items():
        load_part(part, ckpt, name, path)
    return cfg, scene_from_dict(ckpt["scene"]), agent, rnd, obs_norm


def evaluate(model_path, episodes=100, render=None, seed=0):
    """Runs the deterministic policy (the mean action) of a trained model for `episodes`
    episodes (one per env copy) with its saved observation normalisation. Returns a dict:
    success_rate, mean_steps (to the target, over the successful episodes), paths (one
    (steps, 2) array per episode), success (a boolean per episode), scene and seed (the
    model's). `render` is a PNG path for a top view of the paths."""
    cfg, scene, agent, _, obs_norm = load_policy(model_path)
    arena = AGVArena(scene, episodes, seed=seed, target_obs=cfg.target_obs,
                     decision_period=cfg.decision_period)
    obs, _ = arena.reset()
    track, running = [arena.positions], np.ones(episodes, bool)   # every copy's x, z per step
    success, length = np.zeros(episodes, bool), np.zeros(episodes, int)
    while running.any():
        with torch.inference_mode():
            mean = agent.actor(torch.as_tensor(obs_norm.normalise(obs))).numpy()
        obs, _, term, trunc, info = arena.step(mean)
        track.append(info["final_obs"][:, [0, 2]])   # where its step ended, before a restart
        ended = running & (term | trunc)
        success[ended], length[ended] = term[ended], info["episode"]["l"][ended]
        running &= ~ended
    track = np.stack(track, 1)   # (episodes, steps + 1, 2): a path is its episode's part
    result = dict(success_rate=float(success.mean()),
                  paths=[path[:n + 1] for path, n in zip(track, length)],
                  mean_steps=float(length[success].mean()) if success.any() else math.nan,
                  success=success, scene=scene, seed=cfg.seed)
    if render:
        fig, ax = pyplot().subplots(figsize=(5.2, 5.6))
        draw_paths(ax, result)
        ax.plot([], [], color="tab:green", label="reached the target")
        ax.plot([], [], color="tab:purple", label="truncated at MaxStep")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, fontsize=7)
        ax.set_title(f"{cfg.scene}, {cfg.algo}, seed {cfg.seed}: {episodes} episodes, "
                     f"{result['success_rate']:.0%} reach the target\ndeterministic policy (the "
                     "mean action)", fontsize=9)
        save_figure(fig, render, dpi=110)
    return result


def novelty(model_path, grid=40, target=None):
    """Eq. (3)'s r_i for the AGV at rest at each point of a grid over the arena (heading +z,
    `target` in the observation: the first target spot if None), with a checkpoint's RND and
    normaliser: where it is still curious. Returns (xs, zs, r_i, scene): the grid's x and z,
    r_i of shape (grid, grid) with NaN inside shelves, and the checkpoint's scene."""
    cfg, scene, _, rnd, obs_norm = load_policy(model_path)
    h = scene.side / 2 - AGV_RADIUS
    xs = zs = np.linspace(-h, h, grid)
    points = np.array([(x, z) for z in zs for x in xs])
    arena = AGVArena(scene, len(points), seed=0, target_obs=cfg.target_obs,
                     decision_period=cfg.decision_period)
    arena.reset()
    arena.target_positions[:] = scene.targets[0] if target is None else target
    for body, origin, p in zip(arena.bodies, arena.origins, points):
        body.position = tuple(origin + p)
    with torch.inference_mode():
        r_i = rnd.r_i(torch.as_tensor(obs_norm.normalise(arena._observe(np.arange(len(points)))))
                      ).numpy()
    inside = np.array([any(box_distance(p, s) < AGV_RADIUS for s in scene.shelves) for p in points])
    return xs, zs, np.where(inside, np.nan, r_i).reshape(grid, grid), scene


def pyplot():
    """matplotlib's pyplot on the headless Agg backend (imported only when a figure is drawn)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path, dpi=110, tight=True):
    if tight:   # margins that fit the labels, found by drawing the figure once more
        fig.tight_layout()
    write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=dpi))
    pyplot().close(fig)


MIN_EPISODES = 20   # curves start once the window holds this many finished episodes


def curve_axes(title, legend_rows=1):
    """The two panels of every learning-curve figure (Figs. 3, 4, 7, 8): return with the 4.8
    line, and episode length from 0; its legend goes below them, the same in every figure."""
    fig, (ax_r, ax_l) = pyplot().subplots(1, 2, figsize=(10, 3.9))
    fig.subplots_adjust(left=0.07, right=0.985, bottom=0.18 + 0.05 * legend_rows, top=0.87,
                        wspace=0.22)
    ax_r.axhline(SOLVED_RETURN, color="0.5", ls=":", lw=1,
                 label=f"return {SOLVED_RETURN}: the paper's 'solved'")
    for ax, label in ((ax_r, "environment cumulative reward"),
                      (ax_l, "episode length (decisions)")):
        ax.set(xlabel="steps (decisions)", ylabel=label)
        ax.xaxis.set_major_formatter(lambda x, _: f"{x / 1e3:g}k")
        ax.grid(alpha=0.3)
    fig.suptitle(f"{title}\nmeans over the last {EPISODE_WINDOW} finished episodes, drawn once "
                 f"{MIN_EPISODES} have finished", fontsize=9.5)
    return fig, ax_r, ax_l


def finish_curves(fig, ax_r, ax_l, path):
    ax_l.set_ylim(bottom=0)
    handles, labels = ax_r.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 3), fontsize=8,
               frameon=False)
    save_figure(fig, path, dpi=110, tight=False)   # fixed margins: tight_layout costs a third


def curve(rows, key):
    """A metrics column with NaN where fewer than MIN_EPISODES episodes had finished."""
    return np.array([r[key] if r["episodes"] >= MIN_EPISODES else np.nan for r in rows])


def plot_curves(rows, path, title):
    """curves.png: return and episode length against steps, as the paper's Figs. 3, 4, 7, 8."""
    fig, ax_r, ax_l = curve_axes(title)
    steps = [r["global_step"] for r in rows]
    ax_r.plot(steps, curve(rows, "return_mean"), color="tab:blue", label="this run")
    ax_l.plot(steps, curve(rows, "ep_len_mean"), color="tab:blue")
    finish_curves(fig, ax_r, ax_l, path)


def draw_scene(ax, scene, target=None):
    """Top view of a scene on a matplotlib axis: walls, shelves, start and target spots."""
    from matplotlib.patches import Circle, Rectangle
    for i, (x0, z0, x1, z1) in enumerate(scene.boxes):
        ax.add_patch(Rectangle((x0, z0), x1 - x0, z1 - z0, color="0.25" if i < 4 else "tan",
                               ec="0.3", label="shelf" if i == 4 else None))
    for i, spot in enumerate(scene.targets):
        active = target is not None and np.allclose(spot, target)
        ax.add_patch(Circle(spot, TARGET_RADIUS, fc="red" if active else "none", ec="red",
                            ls="-" if active else "--", label="target spot" if i == 0 else None))
    ax.add_patch(Circle(scene.start, AGV_RADIUS, color="tab:blue", label="AGV start"))
    h = scene.side / 2 + WALL_THICKNESS
    ax.set(xlim=(-h, h), ylim=(-h, h), aspect="equal", xlabel="x (m)", ylabel="z (m)")


def draw_paths(ax, result):
    """An evaluation's paths on its scene: green reached the target, purple was truncated."""
    draw_scene(ax, result["scene"])
    for p, ok in zip(result["paths"], result["success"]):
        ax.plot(p[:, 0], p[:, 1], lw=0.9, alpha=0.7, color="tab:green" if ok else "tab:purple")


def record_episodes(model_path, episodes=1, seed=0):
    """The deterministic policy's episodes, one after another, step by step, for animate():
    a list per episode of dicts with the AGV position, heading, target, the 17 rays (what each
    hit and how far), the return so far and, for an RND-PPO model, Eq. (3)'s r_i of the
    observation (None for PPO, whose predictor never trained)."""
    cfg, scene, agent, rnd, obs_norm = load_policy(model_path)
    arena, recorded = AGVArena(scene, 1, seed=seed, target_obs=cfg.target_obs,
                               decision_period=cfg.decision_period), []

    def view(o, ret, done, heading):
        rays, vel = o[0, 8:].reshape(NUM_RAYS, RAY_FEATURES), o[0, 6:8]
        if vel @ vel > HEADING_MIN_SPEED ** 2:   # the arena's rule for the sensors' heading
            heading = math.atan2(vel[1], vel[0])
        with torch.inference_mode():
            r_i = rnd.r_i(torch.as_tensor(obs_norm.normalise(o))).item() \
                if cfg.algo in RND_ALGOS else None
        target = o[0, [3, 5]] + (o[0, [0, 2]] if cfg.target_obs == "agent" else 0.0)
        return dict(pos=o[0, [0, 2]], target=target, heading=heading, ret=ret, done=done,
                    hit=rays[:, :3].argmax(1), dist=rays[:, 3] * scene.ray_length, r_i=r_i)

    obs, _ = arena.reset()
    for _ in range(episodes):
        frames = [view(obs, 0.0, False, math.pi / 2)]
        while not frames[-1]["done"]:
            with torch.inference_mode():
                mean = agent.actor(torch.as_tensor(obs_norm.normalise(obs))).numpy()
            obs, reward, term, trunc, info = arena.step(mean)   # obs: the next step's, or the
            frames.append(view(info["final_obs"], frames[-1]["ret"] + float(reward[0]),  # next
                               bool(term[0] or trunc[0]), frames[-1]["heading"]))     # episode's
            frames[-1]["reached"] = bool(term[0])
        recorded.append(frames)
    return cfg, scene, recorded


GIF_SECONDS = 20.0   # the longest a whole episode.gif plays: under 3 MB at 600 px, 12 frames/s


def animate(model_path, path, episodes=1, seed=0, seconds=10.0, fps=12):
    """episode.gif: the deterministic policy driving, its fading trail, the episode's target and its
    17 rays coloured by what they hit (solid: the 360-degree sensor; dashed: the forward one), the
    step, the return so far, r_i on a log scale, and at each episode's end a banner of how it ended
    (held for a second). Every `stride`-th step is drawn, so that an episode plays in at most
    `seconds` and all in at most GIF_SECONDS. Returns the frame count and each episode's outcome."""
    from matplotlib.animation import PillowWriter
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle
    cfg, scene, recorded = record_episodes(model_path, episodes, seed)
    seconds, frames = min(seconds, GIF_SECONDS / episodes), []
    for k, ep in enumerate(recorded):   # the last step of each episode is shown for a second
        stride = max(1, math.ceil(len(ep) / (seconds * fps)))
        frames += [(k, t) for t in sorted(set(range(0, len(ep), stride)) | {len(ep) - 1})]
        frames += [(k, len(ep) - 1)] * fps
    fig = pyplot().figure(figsize=(7.5, 8.4), dpi=80)   # 600 x 672 pixels
    ax = fig.add_axes((0.1, 0.2, 0.85, 0.68))
    draw_scene(ax, scene)
    colours = {0: "0.35", 1: "red", 2: "0.8"}   # hit: wall or shelf, target, nothing in range
    rays = [ax.add_collection(LineCollection([], lw=1.0, linestyles=style, zorder=3))
            for style in ("solid", "dashed")]
    trail = ax.add_collection(LineCollection([], lw=2.2, color="navy", zorder=4))
    agv = ax.add_patch(Circle((0, 0), AGV_RADIUS, color="navy", zorder=5, label="AGV"))
    goal = ax.add_patch(Circle((0, 0), TARGET_RADIUS, color="red", zorder=2))
    caption = fig.text(0.5, 0.985, "", ha="center", va="top", fontsize=12, family="monospace")
    banner = ax.text(0.5, 0.5, "", transform=ax.transAxes, ha="center", va="center", zorder=9,
                     fontsize=16, bbox=dict(fc="white", ec="0.3", alpha=0.9))
    for colour, label in (("0.35", "ray hits a wall"), ("red", "ray hits the target"),
                          ("0.8", "ray hits nothing"), ("0.35", "forward sensor")):
        ax.plot([], [], color=colour, ls="--" if label == "forward sensor" else "-", label=label)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=3, fontsize=10)
    r_i_all = [f["r_i"] for ep in recorded for f in ep if f["r_i"] is not None]
    if r_i_all:   # r_i now, on a log scale from a tenth of its smallest to its largest
        gauge = fig.add_axes((0.25, 0.905, 0.6, 0.025))
        gauge.set(xscale="log", xlim=(min(r_i_all) / 10, max(r_i_all) * 1.5), yticks=[])
        gauge.tick_params(labelsize=9)
        fig.text(0.23, 0.917, "r_i (Eq. 3)", ha="right", va="center", fontsize=10)
        bar = gauge.barh([0], [min(r_i_all)], left=min(r_i_all) / 10, color="darkorange")[0]

    def draw(frame):
        k, t = frame
        now = recorded[k][t]
        angles = now["heading"] + RAY_OFFSETS
        ends = now["pos"] + now["dist"][:, None] * np.stack([np.cos(angles), np.sin(angles)], 1)
        for i, sensor in enumerate((slice(0, 10), slice(10, NUM_RAYS))):
            rays[i].set_segments([(now["pos"], e) for e in ends[sensor]])
            rays[i].set_color([colours[h] for h in now["hit"][sensor]])
        past = np.array([f["pos"] for f in recorded[k][max(0, t - 60):t + 1]])
        past = np.concatenate([past[:1], past])   # two points at least: a segment at step 0
        trail.set_segments(list(zip(past[:-1], past[1:])))   # the last 60 steps, older fainter
        trail.set_alpha(np.linspace(0.05, 0.9, len(past) - 1))
        agv.center, goal.center = now["pos"], now["target"]
        caption.set_text(f"{cfg.scene}, {cfg.algo}, seed {cfg.seed}, deterministic\nepisode "
                         f"{k + 1}/{len(recorded)}, step {t:4d}, return so far {now['ret']:6.3f}")
        banner.set_text("" if not now["done"] else f"target reached at step {t}"
                        if now["reached"] else f"MaxStep: cut off at step {t}")
        if r_i_all:
            bar.set_width(now["r_i"] - min(r_i_all) / 10)

    writer, tmp = PillowWriter(fps=fps), f"{path}.{os.getpid()}.tmp.gif"   # renamed when done
    try:
        with writer.saving(fig, tmp, dpi=fig.dpi):   # one draw per frame (FuncAnimation: 3)
            for frame in frames:
                draw(frame)
                writer.grab_frame()
        os.replace(tmp, path)
    finally:   # Ctrl-C or a full disk: no half-written GIF stays
        with contextlib.suppress(OSError):
            os.remove(tmp)
        pyplot().close(fig)
    return len(frames), [ep[-1]["reached"] for ep in recorded]


def plot_scenes(out_dir="figures", seed=0):
    """figures/scene_<name>.png for every scene in SCENES: the layout and the 17 rays at start."""
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for scene in SCENES.values():
        arena = AGVArena(scene, seed=seed)
        obs, _ = arena.reset()
        fig, ax = pyplot().subplots(figsize=(5.2, 6.0))
        draw_scene(ax, scene, arena.target_positions[0])
        rays = obs[0, 8:].reshape(NUM_RAYS, RAY_FEATURES)
        for k, angle in enumerate(arena.headings[0] + RAY_OFFSETS):
            end = np.array(scene.start) + rays[k, 3] * scene.ray_length * np.array(
                [np.cos(angle), np.sin(angle)])
            ax.plot(*zip(scene.start, end), lw=0.9, ls="-" if k < 10 else "--",
                    color=["0.45", "red", "tab:cyan"][int(np.argmax(rays[k, :3]))])
        for colour, label in (("0.45", "ray hits wall/shelf"), ("tab:cyan", "ray hits nothing"),
                              ("red", "ray hits target")):
            ax.plot([], [], color=colour, label=label)
        ax.set_title(f"{scene.name}: {scene.side:g} x {scene.side:g} m, MaxStep {scene.max_steps}"
                     f"\nsolid: 360-degree sensor, dashed: 120-degree forward sensor", fontsize=9)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3, fontsize=7)
        paths.append(os.path.join(out_dir, f"scene_{scene.name}.png"))
        save_figure(fig, paths[-1])
    return paths


def plot_novelty_maps(out, path):
    """Eq. (3)'s r_i over the arena after 25, 50, 75 and 100 % of a run's training, a row per
    target spot in the observation, all panels on one log colour scale (so that fading shows)."""
    from matplotlib.colors import LogNorm
    scene = load_policy(snapshot_path(out, 100))[1]
    maps = [[novelty(snapshot_path(out, pct), target=t) for pct in SNAPSHOTS + (100,)]
            for t in scene.targets]
    values = np.concatenate([m[2][np.isfinite(m[2])] for row in maps for m in row])
    norm = LogNorm(vmin=max(values.min(), 1e-3), vmax=values.max())
    fig, axes = pyplot().subplots(len(maps), 4, figsize=(15, 3.7 * len(maps) + 0.5), squeeze=False)
    for row, target, panels in zip(axes, scene.targets, maps):
        for ax, pct, (xs, zs, r_i, _) in zip(row, SNAPSHOTS + (100,), panels):
            im = ax.imshow(r_i, origin="lower", extent=(xs[0], xs[-1], zs[0], zs[-1]),
                           cmap="magma", norm=norm)
            draw_scene(ax, scene, target)
            for patch in ax.patches[:4]:
                patch.set_alpha(0.3)
            ax.set_title(f"after {pct} % of training, target {target}", fontsize=9)
            if pct != SNAPSHOTS[0]:
                ax.set_ylabel("")
    fig.subplots_adjust(left=0.05, right=0.9, bottom=0.06, top=0.9, wspace=0.12, hspace=0.3)
    fig.colorbar(im, ax=axes, fraction=0.02, label="r_i (log scale, shared by all panels)")
    fig.suptitle(f"RND novelty r_i (Eq. 3) of the AGV at rest at each point, with a target in "
                 f"its observation; {os.path.basename(out)}", fontsize=10)
    save_figure(fig, path, dpi=90, tight=False)


def plot_study_curves(metrics, path, title):
    """Mean (line) and min-max over seeds (band) of return and episode length, per algorithm,
    from where every seed's window holds MIN_EPISODES episodes."""
    fig, ax_r, ax_l = curve_axes(title, legend_rows=len(metrics))
    for algo, runs in metrics.items():
        n = min(len(rows) for rows in runs)
        steps = np.array([r["global_step"] for r in runs[0][:n]])
        for ax, key in ((ax_r, "return_mean"), (ax_l, "ep_len_mean")):
            y = np.array([curve(rows[:n], key) for rows in runs])
            ok = ~np.isnan(y).any(0)
            ax.plot(steps[ok], y[:, ok].mean(0), color=COLOURS[algo],
                    label=f"{ALGO_LABELS[algo]}, mean of {len(runs)} seeds")
            ax.fill_between(steps[ok], y[:, ok].min(0), y[:, ok].max(0), color=COLOURS[algo],
                            alpha=0.2, lw=0, label=f"{ALGO_LABELS[algo]}, min-max over seeds")
    finish_curves(fig, ax_r, ax_l, path)


def plot_training_trajectories(outs, path, episodes=6):
    """The paper's Figs. 5-6: deterministic paths after 25, 50, 75 and 100 % of training, a
    row per (algorithm, run directory) of `outs`."""
    fig, axes = pyplot().subplots(len(outs), 4, figsize=(14, 3.8 * len(outs)), squeeze=False)
    for row, (algo, out) in zip(axes, outs):
        for ax, pct in zip(row, SNAPSHOTS + (100,)):
            result = evaluate(snapshot_path(out, pct), episodes)
            draw_paths(ax, result)
            ax.set_title(f"{ALGO_LABELS[algo]},\nseed {result['seed']}, {pct} % trained: "
                         f"{result['success'].sum()} of {episodes} reach", fontsize=9)
    fig.suptitle("deterministic policy (the mean action); green: reached the target, purple: "
                 "truncated at MaxStep", fontsize=10)
    save_figure(fig, path, dpi=90)


# =============================================================================================
# The study: PPO against RND-PPO over seeds (the paper's Section IV, with statistics)
# =============================================================================================

COLOURS = {"ppo": "tab:orange", "rnd_ppo": "tab:blue", "rnd_ppo_count": "tab:green"}
# Section IV: steps at which the paper's figures first reach a return of about 4.8 (its text
# does not say how many runs a curve is)
# (None: PPO never did within 1M steps in complex_dynamic).
PAPER_STEPS = {"simple_static": {"rnd_ppo": 0.18e6, "ppo": 0.39e6},
               "simple_dynamic": {"rnd_ppo": 0.18e6, "ppo": 0.52e6},
               "complex_static": {"rnd_ppo": 0.20e6, "ppo": 0.34e6},
               "complex_dynamic": {"rnd_ppo": 0.24e6, "ppo": None}}
PAPER_RETURN = {"complex_static": 4.85}   # where the paper's step is at another return than 4.8
STUDY_STEPS = 1_000_000   # the paper's budget per run
STUDY_SEEDS = 10          # the README's study: seeds 1-10, the same for every arm
FELL_BELOW = 4.5          # a run that reached SOLVED_RETURN and ended below this fell back


def study_tag(cfg):
    """'' for the study's own settings (the defaults, STUDY_STEPS steps), else the settings that
    differ, e.g. '__beta2.0': a study with other settings keeps its runs and figures apart."""
    reference = Config(algo=cfg.algo, total_timesteps=STUDY_STEPS)
    return "".join(f"__{f.name}{getattr(cfg, f.name)}" for f in dataclasses.fields(Config)
                   if f.name not in ("scene", "algo", "seed", "out")
                   and getattr(cfg, f.name) != getattr(reference, f.name))


def figure_tag(cfg, seeds):
    """study_tag, and '__<k>seeds' for another number of seeds than the README's: a study of
    10 seeds reuses the runs of seeds 1-5, but draws its own figures, leaving the README's."""
    return study_tag(cfg) + ("" if seeds == STUDY_SEEDS else f"__{seeds}seeds")


def study_runs(cfg, scene, seeds):
    """The configs of one study: the three arms on seeds 1..seeds, all else as in cfg."""
    return {algo: [dataclasses.replace(for_algo(cfg, algo), scene=scene, seed=k, out=os.path.join(
        "runs", f"{scene}__{algo}__s{k}{study_tag(cfg)}")) for k in range(1, seeds + 1)]
        for algo in ALGOS}


def for_algo(cfg, algo):
    """cfg for `algo`: where cfg holds its own algorithm's default (ALGO_DEFAULTS), algo's."""
    own = {k: v[algo] for k, v in ALGO_DEFAULTS.items() if getattr(cfg, k) == v[cfg.algo]}
    if algo != "rnd_ppo_count":   # the count is that arm's alone, whatever cfg says
        own["episodic_cell"] = 0.0
    return dataclasses.replace(cfg, algo=algo, **own)


def run_status(cfg):
    """May a study reuse the folder of cfg's run? 'new' (no model.pt there: trained afresh),
    'partial' (this run, resumable), 'done' (this run, its model.pt and last metrics row at
    total_timesteps), or else a sentence that says why the folder's run is not this one: it
    makes the check of --resume (own_run_problem), and the study settings besides."""
    out = run_dir(cfg)
    model, config = snapshot_path(out, 100), os.path.join(out, "config.json")
    metrics = os.path.join(out, "metrics.csv")
    if not os.path.exists(model):   # trained afresh only where the folder is this run's
        return folder_problem(out, cfg) or "new"
    try:
        ckpt, rows = load_checkpoint(model), read_metrics(metrics)
        on_disk = read_config(config) if os.path.isfile(config) else None
    except (OSError, RunError) as e:
        return str(e)
    if on_disk is None:
        return f"{out} has a model.pt but no config.json"
    if not os.path.isfile(metrics):
        return f"{out} has a model.pt but no metrics.csv: its run cannot be counted"
    differ = [f"{k} {on_disk.get(k)!r}, not {v!r}" for k, v in dataclasses.asdict(cfg).items()
              if on_disk.get(k) != v and (k == "total_timesteps" or k not in FREE_SETTINGS)]
    if differ:
        return f"{out} holds a run with other settings than the study's: {', '.join(differ)}"
    problem = own_run_problem(out, model, ckpt, rows, on_disk)
    if problem:
        return f"its model.pt {problem}"
    step = ckpt["global_step"]
    return "done" if step >= cfg.total_timesteps and rows[-1]["global_step"] == step else "partial"


def evaluation(out, episodes=100):
    """The deterministic policy's success rate over `episodes`, kept in eval.json beside
    model.pt with the step of the model it rates (evaluated again when model.pt moves on)."""
    path, model = os.path.join(out, "eval.json"), snapshot_path(out, 100)
    step, saved = load_checkpoint(model)["global_step"], {}
    with contextlib.suppress(OSError, RunError):   # none yet, or damaged: it is only a cache
        saved = read_json(path)
    if saved.get("global_step") != step or saved.get("episodes") != episodes:
        saved = dict(success_rate=evaluate(model, episodes)["success_rate"], global_step=step,
                     episodes=episodes)
        write_atomic(path, lambda f: f.write(json.dumps(saved).encode()))
    rate = saved["success_rate"]   # of this very model: used only if it is a rate
    if not isinstance(rate, (int, float)) or isinstance(rate, bool) or not 0 <= rate <= 1:
        raise RunError(f"{path}: success_rate must be a number in [0, 1], got {rate!r}; delete "
                       "the file to evaluate the model again")
    return rate


def study_worker(stop, parent):
    """A process of the study's pool. Ctrl-C reaches every process: run() handles it itself
    (finish the iteration, save), and `stop` tells the runs still queued not to start. The
    kernel sends SIGTERM when the study's process dies (Linux), and run() saves on SIGTERM."""
    global STUDY_STOP, STUDY_PARENT
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(os, "setpgrp"):   # a terminal's Ctrl-C reaches the study alone, which passes
        os.setpgrp()             # it on once: each run then finishes its iteration
    STUDY_STOP, STUDY_PARENT = stop, parent
    with contextlib.suppress(OSError, AttributeError, TypeError):   # Linux only
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    if os.getppid() != parent:   # it died before that
        os._exit(128 + signal.SIGTERM)

    def watch():   # any OS: a study gone (a new parent) is a SIGTERM, which run() saves on
        while os.getppid() == parent:
            time.sleep(1.0)
        os.kill(os.getpid(), signal.SIGTERM)
    threading.Thread(target=watch, daemon=True).start()


def study_job(cfg, scene):
    """One run of a study, in a worker: trained or resumed, then evaluated. Returns
    (status, solved_at, wall seconds), status 'done', 'stopped' or 'interrupted'."""
    if os.getppid() != STUDY_PARENT:   # the study is gone, so is this worker: no next run
        os._exit(128 + signal.SIGTERM)
    if STUDY_STOP.is_set():
        return "stopped", None, 0.0
    SCENES.setdefault(scene.name, scene)   # a user's scene, registered in the study's process
    model = snapshot_path(run_dir(cfg), 100)
    try:   # a "new" run replaces only a folder with no model.pt: nothing there to continue
        out = run(cfg, resume=model if run_status(cfg) == "partial" else None,
                  overwrite=not os.path.exists(model), quiet=True)
    except Interrupted:   # saved; the study's next call resumes it
        if os.getppid() != STUDY_PARENT:   # the study is gone: so is this worker
            os._exit(128 + signal.SIGTERM)
        return "interrupted", None, 0.0
    if os.getppid() != STUDY_PARENT:   # it ended during the final save: saved, and gone
        os._exit(128 + signal.SIGTERM)
    evaluation(out)
    rows = read_metrics(os.path.join(out, "metrics.csv"))
    return "done", solved_at(rows), rows[-1]["wall_s"]


STUDY_GRACE = 10.0   # s: after a stop signal, the longest the study waits for its runs to save


def run_all(cfgs, jobs):
    """Trains (or resumes) every config, `jobs` runs at a time, each evaluated once at its end,
    with a line as each run ends. A stop signal to the study, or to any of its workers, stops
    all of it: each run saves, the queued ones do not start. Raises RunError, or Interrupted,
    naming the runs that did not finish, if any did not."""
    context = multiprocessing.get_context("spawn")   # fresh processes: no torch state shared
    stop, begin, unfinished, signals, workers = context.Event(), time.perf_counter(), [], [], []
    pool = ProcessPoolExecutor(jobs, context, initializer=study_worker,
                               initargs=(stop, os.getpid()))

    def stop_all(again=False, signum=signal.SIGINT):   # the first time each run saves after its
        stop.set()   # iteration, told the study's own signal; again: at once, the last saved
        for process in workers:
            with contextlib.suppress(OSError):
                if os.name == "posix":
                    os.kill(process.pid, signal.SIGTERM if again else signum)
                elif again:   # Windows: no signal to pass on; the runs stop at the deadline
                    process.terminate()

    def on_signal(signum, frame):   # a signal to the study: it stops, and says so
        signals.append(signum)   # passed on as it came, but SIGHUP, which nohup may ignore
        stop_all(again=len(signals) > 1, signum=getattr(signal, "SIGHUP", None) != signum and
                 signum or signal.SIGTERM)
    previous, futures = {s: signal.signal(s, on_signal) for s in STOP_SIGNALS}, {}
    try:
        futures = {pool.submit(study_job, cfg, get_scene(cfg.scene)): cfg for cfg in cfgs}
        workers += pool._processes.values()   # the pool's processes, started by the first submit
        pending, k, deadline = set(futures), 0, math.inf
        while pending:
            finished, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            for future in finished:
                cfg, k = futures[future], k + 1
                try:
                    status, solved, wall = future.result()
                except BrokenProcessPool:
                    status = "killed"
                except Exception as e:   # a run's own fault: named, the others go on
                    status = "failed"
                    say(f"{cfg.scene} {cfg.algo} seed {cfg.seed}: {first_line(e)}", file=sys.stderr)
                if status != "done":
                    unfinished.append(run_dir(cfg))
                    if status == "interrupted" and not stop.is_set():   # a worker was
                        stop_all()                                       # stopped: so is all
                    continue
                eta = (time.perf_counter() - begin) / k * (len(cfgs) - k)
                say(f"[{k}/{len(cfgs)} done] {cfg.scene} {cfg.algo} seed {cfg.seed}: " + (
                    f"reached {SOLVED_RETURN} at step {solved[0]:,}" if solved else
                    f"did not reach {SOLVED_RETURN}") + f", {wall:.0f} s | ETA {eta / 60:.1f} min")
            if stop.is_set() and deadline == math.inf:
                deadline = time.perf_counter() + STUDY_GRACE
            if time.perf_counter() > deadline:   # a run that has not saved by now: ended
                for process in workers:
                    process.kill()
                unfinished += [run_dir(futures[f]) for f in pending]
                break
    finally:
        # Every worker ends within the grace, while a signal still reaches on_signal: left to the
        # exit, a worker that ignored a SIGTERM while saving could keep the study waiting.
        pool.shutdown(wait=False, cancel_futures=True)
        saved = all(f.done() for f in futures)   # every run has returned: the workers are idle
        grace_end = time.perf_counter() + (3.0 if saved else STUDY_GRACE)
        for process in workers:
            process.join(max(0.0, grace_end - time.perf_counter()))
            if process.is_alive():
                process.kill()
                process.join()
        for s, h in previous.items():
            signal.signal(s, h)
    if signals:
        raise Interrupted("finished runs are kept, and the same command resumes the others",
                          signals[0])
    if unfinished:
        died = any(not os.path.exists(snapshot_path(out, 100)) for out in unfinished)
        raise RunError(f"{len(unfinished)} runs did not finish ({', '.join(sorted(unfinished))})"
                       f": they were {'stopped or killed' if died else 'interrupted'}; the same "
                       "command resumes them")


def random_success(scene, episodes=100, seed=0, decision_period=DECISION_PERIOD):
    """How often the untrained policy's noise, N(0, 1) forces clipped to [-1, 1], reaches the
    target within MaxStep: how sparse a scene's reward is before any learning."""
    arena = AGVArena(scene, episodes, seed=seed, decision_period=decision_period)
    rng = np.random.default_rng(seed)
    arena.reset()
    running, hit = np.ones(episodes, bool), np.zeros(episodes, bool)
    while running.any():
        _, _, term, trunc, _ = arena.step(rng.normal(size=(episodes, 2)))
        hit |= running & term
        running &= ~(term | trunc)
    return float(hit.mean())


def compare(cfg, scenes, seeds, jobs=2, fig_dir="figures"):
    """--compare: trains the three arms (ALGOS) on seeds 1..seeds of each scene (reusing finished
    runs, resuming partial ones), draws figures/<scene>_curves.png and, for every scene but the
    simple ones, the trajectory figure (of a seed that reached 4.8 and of one that did not)
    and the novelty maps, and returns the rows of the results table."""
    runs = {scene: study_runs(cfg, scene, seeds) for scene in scenes}
    every = [c for r in runs.values() for cs in r.values() for c in cs]
    status = {run_dir(c): run_status(c) for c in every}   # every folder checked before any run
    foreign = [why for why in status.values() if why not in ("new", "partial", "done")]
    if foreign:
        raise RunError(f"the study cannot count {len(foreign)} run folders, and trains nothing "
                       f"until they are moved away: {'; '.join(foreign)}")
    todo = [c for c in every if status[run_dir(c)] != "done"]
    say(f"the study: {len(every)} runs, {len(every) - len(todo)} of them done before "
        f"(reused), {len(todo)} to train, {jobs} at a time")
    run_all(todo, jobs)
    os.makedirs(fig_dir, exist_ok=True)
    table = []
    for scene, by_algo in runs.items():
        name = scene + figure_tag(cfg, seeds)
        metrics = {algo: [read_metrics(os.path.join(run_dir(c), "metrics.csv")) for c in cs]
                   for algo, cs in by_algo.items()}
        plot_study_curves(metrics, os.path.join(fig_dir, f"{name}_curves.png"),
                          f"{name}: {seeds} seeds, {cfg.total_timesteps:,} steps each")
        if not scene.startswith("simple"):   # the scenes where the way is long
            shown = []   # per algorithm, the solved seed whose mean action does best, and
            for algo, cs in by_algo.items():   # the first one that did not reach 4.8
                solved = [run_dir(c) for c, m in zip(cs, metrics[algo]) if solved_at(m)]
                failed = [run_dir(c) for c, m in zip(cs, metrics[algo]) if not solved_at(m)]
                shown += [(algo, max(solved, key=evaluation))] if solved else []
                shown += [(algo, failed[0])] if failed else []
            plot_training_trajectories(shown, os.path.join(fig_dir, f"{name}_trajectories.png"))
            plot_novelty_maps(run_dir(by_algo["rnd_ppo"][0]),
                              os.path.join(fig_dir, f"{name}_novelty.png"))
        # the scene's, the same for every arm: how often noise finds a target, and can 4.8 be had
        random = random_success(scene, decision_period=cfg.decision_period)
        reach = in_reach(get_scene(scene), cfg.decision_period)
        for algo, ms in metrics.items():
            table.append(dict(scene=scene, algo=algo, solved=[solved_at(m) for m in ms],
                              seeds=seeds, budget=cfg.total_timesteps, random=random,
                              paper=PAPER_STEPS.get(scene, {}).get(algo), reach=reach,
                              final_return=mean_of([m[-1]["return_mean"] for m in ms]),
                              final_len=mean_of([m[-1]["ep_len_mean"] for m in ms]),
                              fell=sum(bool(solved_at(m)) and m[-1]["return_mean"] < FELL_BELOW
                                       for m in ms), area=[curve_area(m) for m in ms],
                              resumed=sum(bool(resumed_at(run_dir(c))) for c in by_algo[algo]),
                              success=np.mean([evaluation(run_dir(c)) for c in by_algo[algo]])))
        trained = sum(c in todo for cs in by_algo.values() for c in cs)
        say(f"{scene}: {trained} runs trained, {len(ALGOS) * seeds - trained} reused; figures in "
            f"{fig_dir}/")
    return table


def curve_area(rows):
    """A score of a run's whole curve: the mean of return_mean over all rows of its
    metrics.csv, a row before any episode has ended counting as -1 (an episode cut at MaxStep)."""
    return float(np.mean([r["return_mean"] if r["episodes"] else -1.0 for r in rows]))


def improvement(x, y):
    """The probability of improvement of Agarwal et al. (2021): that a run of arm X reaches 4.8
    sooner than a run of arm Y, P(X < Y) + P(X = Y) / 2 over all pairs. x, y: each run's step
    to 4.8, inf for one that never got there (so two of those tie at 1/2)."""
    x, y = np.asarray(x, dtype=float)[..., :, None], np.asarray(y, dtype=float)[..., None, :]
    return np.mean((x < y) + 0.5 * (x == y), axis=(-2, -1))


def bootstrap(statistic, *arms, draws=4000, seed=0, method="linear"):
    """statistic(*arms) and its 95 % percentile-bootstrap interval, the runs of each arm
    resampled within it: (value, low, high). `method`: np.percentile's."""
    rng = np.random.default_rng(seed)
    resampled = [rng.choice(np.asarray(a, dtype=float), (draws, len(a))) for a in arms]
    low, high = np.percentile(statistic(*resampled), [2.5, 97.5], method=method)
    return float(statistic(*map(np.asarray, arms))), float(low), float(high)


def mean_of(values):
    """The mean of the values that exist (a run with no finished episode has none), or NaN."""
    values = [v for v in values if not math.isnan(v)]
    return float(np.mean(values)) if values else math.nan


def wilson(k, n, z=1.96):
    """The 95 % Wilson score interval of a success rate k/n: (low, high)."""
    p, d = k / n, 1 + z ** 2 / n
    centre = (p + z ** 2 / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z ** 2 / (4 * n ** 2)) / d
    return max(0.0, centre - half), min(1.0, centre + half)


def results_markdown(table):
    """The README's results table from compare()'s rows. The median counts every seed, one
    that never got there as later than any (so it is "-" once half the seeds failed); the
    intervals say what so few seeds can tell apart."""
    lines = [f"| scene | algo | seeds at {SOLVED_RETURN} (95 % interval) | median step to it (95 % "
             f"interval) | the paper's figure | mean return over training (95 % interval) | "
             f"fell below {FELL_BELOW} | final return | final length | deterministic success | "
             "random success |", "| --- " * 11 + "|"]
    for r in table:
        mega = lambda x: f"{x / 1e6:.2f}M" if math.isfinite(x) else f">{r['budget'] / 1e6:g}M"
        got = [x[0] for x in r["solved"] if x]
        low, high = wilson(len(got), r["seeds"])
        # the median's interval, seeds resampled; inverted_cdf: an order statistic, even among infs
        median, m_low, m_high = bootstrap(lambda a: np.median(a, -1), got + [math.inf] * (
            r["seeds"] - len(got)), method="inverted_cdf")
        steps = f"{mega(median)} ({mega(m_low)} to {mega(m_high)})" if got else \
            f"- (none within {r['budget'] / 1e6:g}M)"
        paper = f"{r['paper'] / 1e6:.2f}M" if r.get("paper") else "not within 1M" if \
            r["algo"] in PAPER_STEPS.get(r["scene"], {}) else "not in the paper"
        if r.get("paper") and r["scene"] in PAPER_RETURN:
            paper += f", at {PAPER_RETURN[r['scene']]}"
        final = ["-" if math.isnan(r[k]) else f"{r[k]:.{d}f}" for k, d in (("final_return", 2),
                                                                           ("final_len", 0))]
        algo = r["algo"] + (" (beyond the paper)" if "beyond" in ALGO_LABELS[r["algo"]] else "")
        count = f"{len(got)}/{r['seeds']} ({low:.0%}-{high:.0%})" if r.get("reach", True) else \
            f"out of reach at this period: {len(got)}/{r['seeds']}"   # not a learning failure
        area = "{:.2f} ({:.2f} to {:.2f})".format(*bootstrap(lambda a: a.mean(-1), r["area"]))
        lines.append(f"| {r['scene']} | {algo} | {count} | {steps} | {paper} | {area} | {r['fell']}"
                     f" | {final[0]} | {final[1]} | {r['success']:.0%} | {r['random']:.0%} |")
    resumed = sum(r.get("resumed", 0) for r in table)   # they went on with new episodes
    return "\n".join(lines) + "\n" + (f"\nRuns resumed after a stop: {resumed} of "
                                      f"{sum(r['seeds'] for r in table)} (resumes.json).\n"
                                      if resumed else "")


IMPROVEMENT = (("rnd_ppo", "ppo"), ("rnd_ppo_count", "rnd_ppo"))   # the pairs the study weighs


def improvement_markdown(table):
    """Per scene, the probability that a run of one arm reaches 4.8 sooner than a run of
    another (improvement), with its bootstrap interval, for the pairs of IMPROVEMENT."""
    steps = {(r["scene"], r["algo"]): [x[0] if x else math.inf for x in r["solved"]]
             for r in table}
    lines = ["| scene | " + " | ".join(f"{a} sooner than {b} (95 % interval)"
                                       for a, b in IMPROVEMENT) + " |",
             "| --- " * (1 + len(IMPROVEMENT)) + "|"]
    for scene in dict.fromkeys(r["scene"] for r in table):
        cells = ["{:.2f} ({:.2f} to {:.2f})".format(*bootstrap(improvement, steps[scene, a],
                                                               steps[scene, b]))
                 if (scene, a) in steps and (scene, b) in steps else "-" for a, b in IMPROVEMENT]
        lines.append(f"| {scene} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_readme_results(markdown, readme="README.md"):
    """Replaces the block between the results markers of the README with `markdown`."""
    start, end = "<!-- results:start -->", "<!-- results:end -->"
    with open(readme) as f:
        text = f.read()
    if start not in text or end not in text:
        raise ValueError(f"{readme} has no {start} ... {end} block for the results")
    head, rest = text.split(start)
    text = head + start + "\n" + markdown + end + rest.split(end, 1)[1]
    write_atomic(readme, lambda f: f.write(text.encode()))


# =============================================================================================
# Benchmark (--benchmark)
# =============================================================================================

def benchmark_env(scene, num_envs, decisions=300, seed=0, period=DECISION_PERIOD):
    """Env steps per second (decisions x copies) under uniform random actions, obs included."""
    arena = AGVArena(scene, num_envs, seed=seed, decision_period=period)
    arena.reset()
    actions = np.random.default_rng(seed).uniform(-1, 1, (decisions, num_envs, 2))
    start = time.perf_counter()
    for a in actions:
        arena.step(a)
    return decisions * num_envs / (time.perf_counter() - start)


def timed_run(cfg):
    """Training steps/s of a run() of cfg, as its metrics.csv gives them (nothing timed inside)."""
    with tempfile.TemporaryDirectory() as out:
        run(dataclasses.replace(cfg, out=out), quiet=True)
        return read_metrics(os.path.join(out, "metrics.csv"))[-1]["sps"]


# what --benchmark's profile reports: a function's time with what it calls (cProfile's
# cumtime), and for a second function, only its calls from the first (line 5's env steps)
PHASES = {"line 5: collect": (collect,), "  of it, the env: AGVArena.step": (AGVArena.step,
                                                                              collect),
          "lines 7-12: train_predictor": (train_predictor,), "lines 17-20: ppo_update":
          (ppo_update,), "run files: RunFiles.log": (RunFiles.log,)}


def profile_shares(cfg):
    """The share of a run()'s time spent in each of PHASES, read by cProfile (nothing patched;
    its own cost per call inflates the phases made of many small Python calls)."""
    profiler = cProfile.Profile()
    with tempfile.TemporaryDirectory() as out:
        profiler.runcall(run, dataclasses.replace(cfg, out=out), quiet=True)
    table = pstats.Stats(profiler).stats   # (file, line, name): (.., cumtime, {caller: ..})
    total = max(entry[3] for entry in table.values())   # run()'s own cumtime: all of it
    key = lambda f: (f.__code__.co_filename, f.__code__.co_firstlineno, f.__code__.co_name)
    entry = lambda f: table.get(key(f), (0, 0, 0, 0.0, {}))   # f's, or nothing if never called
    return {phase: (entry(f)[4].get(key(caller[0]), (0, 0, 0, 0.0)) if caller else entry(f))[3]
            / total for phase, (f, *caller) in PHASES.items()}   # [3]: the cumtime


def benchmark(cfg, train_steps=51_200):
    """--benchmark: the env's decisions/s, each arm's training steps/s, and where a run's time
    goes (profile_shares)."""
    import matplotlib
    validate(cfg)
    say(f"machine: {os.cpu_count()} cores; torch {torch.__version__} on {cfg.torch_threads} "
        f"thread(s), numpy {np.__version__}, pymunk {pymunk.version}, matplotlib "
        f"{matplotlib.__version__}\nenv steps/s, {cfg.scene}, random actions: " + ", ".join(
              f"{benchmark_env(cfg.scene, n, period=cfg.decision_period):,.0f} at {n} envs"
              for n in (1, 16, 64)))
    cfg = dataclasses.replace(cfg, total_timesteps=train_steps)
    timed_run(dataclasses.replace(cfg, total_timesteps=cfg.warmup_steps + 4096))   # warm-up
    say(f"\ntraining steps/s, a {train_steps:,}-step run of {cfg.num_envs} envs x "
        f"{cfg.num_steps} decisions: " + ", ".join(
              f"{algo} {timed_run(for_algo(cfg, algo)):,.0f}" for algo in ALGOS))
    shares = [profile_shares(for_algo(cfg, algo)) for algo in ALGOS]
    say(f"\nwhere a run's time goes (cProfile, which slows Python calls):\n  {'':36s}" +
        "".join(f"{algo:>14s}" for algo in ALGOS))
    for phase in PHASES:
        say(f"  {phase:36s}" + "".join(f"{share[phase]:>14.0%}" for share in shares))


# =============================================================================================
# Explain: Algorithm 1 shown as it runs (--explain), from the first iteration's record
# =============================================================================================

def stats(x):
    x = np.asarray(x, dtype=np.float64)
    return f"mean {x.mean():.3g}, std {x.std():.3g}, min {x.min():.3g}, max {x.max():.3g}"


def explain_lines(record, cfg, total):
    """(heading, the pseudocode line in our words, what it produced) for each block of
    Algorithm 1 in one iteration's record of a run of `total` steps."""
    state, H = record["state"], record["ret"].shape[-1]
    agent, rnd, obs_norm = state["agent"], state["rnd"], state["obs_norm"]
    size = lambda net: f"{sum(p.numel() for p in net.parameters()):,} parameters"
    std = np.sqrt(obs_norm.var)
    rnd_on, T, num_envs = cfg.algo in RND_ALGOS, cfg.num_steps, cfg.num_envs
    warmup = math.ceil(cfg.warmup_steps / num_envs) * num_envs
    a, r_e, v = record["a"], record["r_e"], record["v"]
    yield "Lines 1-3", "the inputs (Config); initialise the policy and critic theta, RND's " \
        "target phi and predictor phi_hat", [
            f"theta: actor {size(agent.actor)} and a log-std per force (std " + (
                f"capped at {math.exp(agent.log_std_max):g})," if agent.log_std_max < math.inf
                else "not capped),"),
            f"       critic {size(agent.critic)}, {H} value head" + "s" * (H > 1),
            f"phi (f, fixed) and phi_hat (f_hat, trained): {size(rnd.f)} each"]
    yield "warm-up", "before line 4, random decisions set the observation statistics (RND's " \
        "recipe)", [f"{warmup:,} decisions, so that the first s_t of line 5 is normalised too"]
    yield "Line 4", "for m = 1 to M", [
        f"M = ({total:,} steps - {warmup:,} of warm-up) / ({num_envs} envs x T = {T} "
        f"decisions) = {math.ceil((total - warmup) / (num_envs * T)):,}; here m = {record['m']}, "
        "the first"]
    yield "Line 5", "collect T_m = {s_t, s_t+1, a_t, r_e_t} by running pi_theta", [
        f"T_m, (T, num_envs, ...): s_t {record['s_hat'].shape}, s_t+1 {record['s_next'].shape}, "
        f"a_t {a.shape}, r_e {r_e.shape}",
        f"a_t: {stats(a)}; {np.mean(np.abs(a) > 1):.0%} outside [-1, 1] (the env clips)",
        f"r_e: {np.sum(r_e < 0):,} x {r_e.min():.4g} (Eq. 2's step penalty), "
        f"{np.sum(r_e > 0)} x +{R_GOAL:g} (target touched)",
        f"{record['done'].sum()} episodes ended, {record['terminated'].sum()} of them at the "
        "target"]
    yield "Line 6", "update the observation normalisation parameters with T_m", [
        f"over {obs_norm.count:,.0f} observations now: position x mean {obs_norm.mean[0]:.2f} "
        f"std {std[0]:.2f}, ray 0 distance mean {obs_norm.mean[11]:.2f} std {std[11]:.2f}"]
    if rnd_on:
        with torch.inference_mode():
            after = rnd.r_i(torch.as_tensor(obs_norm.normalise(record["s_next"]))).numpy()
        text = [f"r_i, Eq. (3), on s_t+1:             {stats(record['r_i'])}",
                f"after N_pre = {cfg.n_pre} Adam steps of f_hat: {stats(after)}"]
        if record["r_i_counted"] is not None:
            text += [f"(the count, beyond the paper) r_i divided by the root of this "
                     f"episode's visits to the AGV's {cfg.episodic_cell:g} m cell:",
                     f"  1 / sqrt(visits) {stats(record['episodic_factor'])}",
                     f"  r_i_counted {stats(record['r_i_counted'])}"]
    else:
        text = ["PPO: no intrinsic reward, the predictor is not trained (r_i = 0)"]
    yield "Lines 7-12", "for N_pre steps: r_i = ||f_hat(s_t+1) - f(s_t+1)||^2 (Eq. 3), and " \
        "an Adam step of phi_hat on a minibatch's mean r_i", text
    yield "Lines 13-14", "normalise r_i and r_e", [
        f"r_i_hat = r_i / {float(state['r_i_norm'].scale):.4g}: {stats(record['r_i_hat'])}"
        if rnd_on else "r_i_hat = 0 (PPO)",
        f"r_e_hat = r_e / {float(state['r_e_norm'].scale):.4g}: {stats(record['r_e_hat'])}"
        if cfg.norm_r_e else "r_e_hat = r_e, not rescaled (--norm-r-e: as the paper)",
        "(a scale is the running std of that reward's discounted return)"]
    beta = cfg.beta if rnd_on else 0.0
    if H == 1:
        text = [f"r = {cfg.alpha:g} r_e_hat + {beta:g} r_i_hat:  {stats(record['r'])}"]
    else:
        text = ["with two value heads the sum is taken over the advantages (line 16):",
                f"  A_t = A_e of {cfg.alpha:g} r_e_hat (value head V_e) + A_i of {beta:g} "
                "r_i_hat (value head V_i)" + (", halved (--adv-norm ml-agents: their mean)"
                                              if cfg.adv_norm == "ml-agents" else "")]
    yield "Line 15", "total reward r = alpha r_e_hat + beta r_i_hat", text
    ret, heads = record["ret"], []
    if H == 2:
        heads = [f"  A_e (gamma {cfg.gamma:g}, ends with the episode): "
                 f"{stats(ret[..., 0] - v[..., 0])}",
                 f"  A_i (gamma_i {cfg.gamma_i:g}, bootstrapped at every end): "
                 f"{stats(ret[..., 1] - v[..., 1])}"]
    ev = explained_variance(ret.sum(-1), v.sum(-1))
    yield "Line 16", "advantages A_t with the value V (GAE)", [
        f"advantages A_t{', normalised over T_m' * (cfg.adv_norm == 'ml-agents')}: "
        f"{stats(record['adv'])}"] + heads + [
        f"returns A_t + V(s_t): {stats(ret.sum(-1))}",
        f"V(s_t) explains {ev:.0%} of the returns' variance (100 %: it predicts them; 0: no "
        "better than their mean)"]
    text, eps = [], cfg.clip_eps
    clipped = lambda ratio: ((ratio - 1).abs() > eps).float().mean().item()
    for k, steps in enumerate(record["updates"], 1):
        log_ratio = torch.cat([s["logp"] - s["logp_old"] for s in steps])
        ratio, kl = log_ratio.exp(), ((log_ratio.exp() - 1) - log_ratio).mean().item()
        text += [f"epoch {k}/{cfg.epochs} ({len(steps)} minibatches), the last's policy loss "
                 f"{steps[-1]['policy_loss'].item():+.4f}, value loss "
                 f"{steps[-1]['value_loss'].item():.3g}, entropy {steps[-1]['entropy'].item():.3f}",
                 f"  ratio pi/pi_old (Eq. 5) in [{ratio.min().item():.3f}, "
                 f"{ratio.max().item():.3f}]; {clipped(ratio):.1%} outside [{1 - eps:g}, "
                 f"{1 + eps:g}], where Eq. (6) clips it; approx KL {kl:.2e}"]
    yield "Lines 17-20", "for E epochs, each minibatch of B: maximise L(theta) of Eq. (6) " \
        "with Adam", text


def explain(cfg):
    """--explain: one iteration of Algorithm 1, printed line by line; writes nothing."""
    total = validate(cfg).total_timesteps
    cfg = validate(dataclasses.replace(cfg, total_timesteps=math.ceil(
        cfg.warmup_steps / cfg.num_envs) * cfg.num_envs + cfg.num_envs * cfg.num_steps))
    say(f"Algorithm 1, one iteration: {cfg.scene}, {cfg.algo}, seed {cfg.seed}, "
        f"T = {cfg.num_steps} decisions x {cfg.num_envs} envs")
    for head, words, text in explain_lines(next(train(cfg)), cfg, total):
        say(f"\n{head}: {words}")
        for line in text:
            say("  " + line)


# =============================================================================================
# Command line
# =============================================================================================

EXAMPLES = """examples:
  python rnd_ppo_agv.py --scene simple_static         # train the paper's RND-PPO
  python rnd_ppo_agv.py --scene simple_static --algo ppo            # the PPO baseline
  python rnd_ppo_agv.py --scene simple_static --algo rnd_ppo_count  # beyond the paper
  python rnd_ppo_agv.py --eval runs/simple_static__rnd_ppo__s1/model.pt --render
  python rnd_ppo_agv.py --eval runs/simple_static__rnd_ppo__s1/model.pt --gif   # episode.gif
  python rnd_ppo_agv.py --scene simple_static --explain   # Algorithm 1, line by line
  python rnd_ppo_agv.py --compare --scene all --seeds 5   # the study of the README
  python rnd_ppo_agv.py --benchmark                   # steps/s, and where the time goes
  python rnd_ppo_agv.py --plot-scenes                 # figures/scene_<name>.png"""


MAX_EVAL_EPISODES, MAX_GIF_EPISODES = 10_000, 20   # an episode is an env copy; a GIF 25 s


def finite_float(text):
    """A flag's float: a number that underflows to 0 (1e-400) is refused, not taken as 0."""
    value = float(text)
    if value == 0 and any(c in "123456789" for c in text.split("e")[0].split("E")[0]):
        raise argparse.ArgumentTypeError(f"{text} is too small for a float (it would be 0)")
    return value


def flag_options(field):
    """argparse options of a Config field: the type of its annotation (a bool is --x/--no-x);
    not given, it stays unset, so that --resume can tell the given flags from the saved ones."""
    own = ALGO_DEFAULTS.get(field.name, {})
    default = {"scene": f"simple_static; {', '.join(SCENES)}",
               "out": "runs/<scene>__<algo>__s<seed>"}.get(field.name, field.default)
    default = ", ".join(f"{a} {v:g}" for a, v in own.items()) if own else default
    kind = {"action": argparse.BooleanOptionalAction} if field_type(field) is bool else \
        {"type": finite_float if field_type(field) is float else field_type(field)}
    if field.name in MODES:   # --adv-norm alone: its first mode after off, the old "on"
        kind.update(nargs="?", const=MODES[field.name][1], metavar="|".join(MODES[field.name]))
    return dict(dest=field.name, default=argparse.SUPPRESS,
                help=f"{field.metadata['help']} (default: {default})", **kind)


def build_parser():
    parser = argparse.ArgumentParser(
        description="RND-PPO for AGV path planning (arXiv 2404.12594). Trains the paper's "
        "RND-PPO (or --algo ppo, the baseline, or rnd_ppo_count, beyond the paper) on a "
        "warehouse scene unless another action is given.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    group = parser.add_argument_group("what to do (one of these; default: train)")
    actions = group.add_mutually_exclusive_group()
    actions.add_argument("--resume", metavar="MODEL_PT", help="continue the run of this model.pt "
                         "(its settings; --total-timesteps may extend it)")
    actions.add_argument("--eval", metavar="MODEL_PT", help="evaluate this model.pt's "
                         "deterministic policy (the mean action)")
    actions.add_argument("--compare", action="store_true", help="the study: the three --algo arms "
                         f"on seeds 1..--seeds of --scene (or all), {STUDY_STEPS:,} steps each")
    actions.add_argument("--explain", action="store_true", help="print what each line of "
                         "Algorithm 1 produces in one iteration (writes nothing)")
    actions.add_argument("--benchmark", action="store_true",
                         help="env and training steps/s, and where an iteration's time goes")
    actions.add_argument("--plot-scenes", action="store_true",
                         help="write figures/scene_<name>.png for every scene")
    group.add_argument("--quiet", action="store_true", help="no progress lines")
    group.add_argument("--overwrite", action="store_true",
                       help="let a new run replace the run in its directory")
    group.add_argument("--episodes", type=int, default=None,
                       help="episodes for --eval (default: 100) or --gif (default: 1)")
    group.add_argument("--render", action="store_true",
                       help="with --eval: trajectories.png next to model.pt")
    group.add_argument("--gif", action="store_true",
                       help="with --eval: episode.gif next to model.pt")
    group.add_argument("--seeds", type=int, default=None,
                       help=f"seeds per algorithm for --compare (default: {STUDY_SEEDS})")
    group.add_argument("--jobs", type=int, default=None,
                       help="runs at a time for --compare (default: 2)")
    groups = {}
    for field in dataclasses.fields(Config):   # one flag per Config field; only given ones
        name = field.metadata["group"]
        groups.setdefault(name, parser.add_argument_group(name)).add_argument(
            "--" + field.name.replace("_", "-"), **flag_options(field))
    return parser


def study(given, seeds, jobs):
    """--compare from the command line: check everything, train, draw, tabulate."""
    if "out" in given:
        raise ValueError("--compare writes runs/<scene>__<algo>__s<seed>/; drop --out")
    if not (1 <= seeds <= 1000 and 1 <= jobs <= 64):
        raise ValueError(f"--seeds must lie in 1..1000 and --jobs in 1..64, got {seeds} and {jobs}")
    scenes = list(SCENES) if given.get("scene") == "all" else [given.get("scene", Config.scene)]
    cfg = Config(**{**given, "total_timesteps": given.get("total_timesteps", STUDY_STEPS)})
    for scene, algo in ((s, a) for s in scenes for a in ALGOS):
        validate(dataclasses.replace(for_algo(cfg, algo), scene=scene))
    rows = compare(cfg, scenes, seeds, jobs)
    table = results_markdown(rows) + "\n" + improvement_markdown(rows)
    tag = figure_tag(cfg, seeds) + ("" if scenes == list(SCENES) else "__" + "__".join(scenes))
    os.makedirs("figures", exist_ok=True)
    write_atomic(os.path.join("figures", f"results{tag}.md"), lambda f: f.write(table.encode()))
    say(table)
    if not tag:   # the README shows the study of its own settings only, where there is one
        try:
            write_readme_results(table)
        except (OSError, ValueError) as e:
            say(f"the table is in figures/results.md; README.md not updated ({first_line(e)})")


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(Config) if f.name in args}
    if (args.render or args.gif) and args.eval is None:
        parser.error("--render and --gif draw a trained model: give --eval MODEL_PT too")
    action = next((a for a in ("resume", "eval", "compare", "explain", "benchmark",
                               "plot_scenes") if getattr(args, a) not in (None, False)), "train")
    meaningless = [flag for flag, where in (
        ("--episodes", args.episodes is not None and action != "eval"),
        ("--seeds", args.seeds is not None and action != "compare"),
        ("--jobs", args.jobs is not None and action != "compare"),
        ("--overwrite", args.overwrite and action != "train"),
        ("--render", args.render and args.gif)) if where]
    meaningless += [f"--{k.replace('_', '-')}" for k in given if action == "eval" or (
        action == "plot_scenes" and k != "decision_period")]   # a model's own, or no run's
    if meaningless:
        where = "when training" if action == "train" else "with --" + action.replace("_", "-")
        parser.error(f"{', '.join(meaningless)} mean{'s' * (len(meaningless) == 1)} nothing "
                     f"{where}"
                     f"{' (--render and --gif: one of them)' if args.render and args.gif else ''}"
                     "; drop " + ("it" if len(meaningless) == 1 else "them"))
    for flag, path in (("--eval", args.eval), ("--resume", args.resume)):
        if path is not None and not path.strip():
            parser.error(f"{flag} needs the path of a model.pt, got an empty one")
    try:
        if args.plot_scenes:
            validate(Config(**given))   # the decision period, before anything is drawn
            for path in plot_scenes():
                say("wrote", path)
            say(route_table(given.get("decision_period", DECISION_PERIOD)))
        elif args.benchmark:
            benchmark(Config(**given))
        elif args.explain:
            explain(Config(**given))
        elif args.compare:
            study(given, STUDY_SEEDS if args.seeds is None else args.seeds,
                  2 if args.jobs is None else args.jobs)
        elif args.eval is not None:
            episodes = (1 if args.gif else 100) if args.episodes is None else args.episodes
            most = MAX_GIF_EPISODES if args.gif else MAX_EVAL_EPISODES   # one env copy each
            if not 1 <= episodes <= most:
                raise ValueError(f"--episodes must lie in 1..{most:,} for "
                                 f"{'--gif' if args.gif else '--eval'}, got {episodes}")
            folder = os.path.dirname(args.eval) or "."
            if (args.render or args.gif) and not os.access(folder, os.W_OK):
                raise RunError(f"cannot write a figure in {folder}: the folder is read-only")
            if args.gif:
                gif = os.path.join(folder, "episode.gif")
                frames, reached = animate(args.eval, gif, episodes)
                say(f"{args.eval}, the deterministic policy (the mean action): reached the "
                    f"target in {sum(reached)} of {episodes} episodes; wrote {gif} ({frames} "
                    "frames)")
                return 0
            render = os.path.join(folder, "trajectories.png") if args.render else None
            result = evaluate(args.eval, episodes, render)
            say(f"{args.eval}, the deterministic policy (the mean action): success rate "
                f"{result['success_rate']:.0%} over {episodes} episodes, " + (
                      f"mean steps to the target {result['mean_steps']:.1f}"
                      if result["success"].any() else "none reached the target"))
            if render:
                say("wrote", render)
        else:
            if args.resume:   # the saved settings, but for how long and where to run
                fixed = set(given) - {"total_timesteps", "device", "torch_threads"}
                if fixed:
                    raise ValueError(f"--resume keeps the run's settings; drop {sorted(fixed)}")
                # its settings (run() reads and checks the checkpoint again under the lock);
                # its device: this machine's
                saved = load_checkpoint(args.resume)["config"]
                cfg = Config(**{**saved, "device": "auto", **given, "out": ""})
            else:
                cfg = Config(**given)
            out = run(cfg, resume=args.resume, overwrite=args.overwrite, quiet=args.quiet)
            rows = read_metrics(os.path.join(out, "metrics.csv"))
            solved = solved_at(rows)
            outcome = (f"first reached {SOLVED_RETURN} at step {solved[0]:,.0f} "
                       f"({solved[1]:.1f} s)" if solved else f"did not reach {SOLVED_RETURN} in "
                       f"{rows[-1]['global_step'] if rows else 0:,.0f} steps")
            say(f"{cfg.scene}, {cfg.algo}, seed {cfg.seed}: the return over the last "
                f"{EPISODE_WINDOW} episodes {outcome}")
            say(f"run saved in {out}/ (metrics.csv, model.pt, curves.png, config.json)")
    except ValueError as e:   # a bad flag or setting: the usage form
        parser.error(str(e))
    except (RunError, FloatingPointError, OSError) as e:   # a fault at run time: one line
        say(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:   # 128 + the signal, as a shell reports it: SIGINT 130
        # All is saved: a further signal while this is said must not kill the exit (-2, not 130)
        previous = {s: signal.signal(s, signal.SIG_IGN) for s in STOP_SIGNALS}
        say(f"interrupted: {e}" if str(e) else "interrupted", file=sys.stderr)
        for s, handler in previous.items():
            signal.signal(s, handler)
        return 128 + getattr(e, "signum", signal.SIGINT)
    return 0


if __name__ == "__main__":
    code = main()
    for s in STOP_SIGNALS:   # all is saved: a signal during the exit must not make it -2
        signal.signal(s, signal.SIG_IGN)
    raise SystemExit(code)
