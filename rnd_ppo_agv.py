"""RND-PPO for AGV path planning: a single-file reference implementation.

Re-creates "Random Network Distillation Based Deep Reinforcement Learning for AGV Path
Planning" (Yin, Su, Lin, Zhen, Festl, Watzenig; arXiv 2404.12594). The paper used Unity and
ML-Agents; this file replaces them with pymunk (2-D physics), numpy (ray sensors) and torch.

Reading order (search for the section titles):
  Section II   -- the arena: scenes, shelves, pymunk physics, Eq. (2) reward, 76-float observation
  Benchmark and figures
  Command line

Run:
  python rnd_ppo_agv.py --benchmark          # env steps per second at 1, 16 and 64 envs
  python rnd_ppo_agv.py --plot-scenes        # figures/scene_<name>.png, the paper's Fig. 1
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time

import numpy as np
import pymunk

# =============================================================================================
# Section II -- the AGV path-planning arena
# =============================================================================================
# The paper's scenes live in Unity's X-Z plane at height Y = 0.5. Here the plane is pymunk's
# 2-D plane: a position (x, z) in metres, the arena centred on the origin.

AGV_RADIUS = 0.5          # agent and target are spheres of radius 0.5 (Section IV-A)
TARGET_RADIUS = 0.5
HEIGHT_Y = 0.5            # the constant Y of every body; kept in the observation as the paper does
AGV_MASS = 1.0            # ML-Agents' RollerBall agent
FORCE_MAX = 10.0          # N; action 1.0 = RollerBall's force multiplier 10
TOP_SPEED = 4.0           # m/s reached under a full, held force (set through the damping below)
PHYSICS_DT = 0.02         # s; Unity's fixed time step
DECISION_PERIOD = 5       # physics steps per decision, action held (ML-Agents DecisionRequester)
# Linear damping: pymunk multiplies velocities by DAMPING**dt each step, then adds F/m*dt.
# At top speed the two balance: v = v*DAMPING**dt + F/m*dt  =>  DAMPING**dt = 1 - F*dt/(m*v).
DAMPING = (1.0 - FORCE_MAX * PHYSICS_DT / (AGV_MASS * TOP_SPEED)) ** (1.0 / PHYSICS_DT)
HEADING_MIN_SPEED = 0.05  # m/s; below this the forward sensor keeps its last heading
WALL_THICKNESS = 1.0
# pymunk finds a contact only once bodies overlap, so a fast AGV sinks up to one physics step
# (TOP_SPEED * PHYSICS_DT = 8 cm) into a wall before it is pushed back. Walls and shelves get a
# thin collision skin, like PhysX's contact offset in Unity, so the AGV stays out of the box
# the rays see.
CONTACT_SKIN = 0.04
R_GOAL = 5.0              # Eq. (2): reward on the decision that touches the target
WALL, AGV, TARGET = 1, 2, 3  # pymunk collision types; also categories 1 << type for filters

# Ray sensors (Section II): 10 rays over 360 degrees and 7 rays over 120 degrees facing forward,
# as offsets from the heading. ML-Agents encodes each ray as [one-hot tag..., nothing hit, dist].
RAY_OFFSETS = np.deg2rad(np.concatenate([np.arange(10) * 36.0, np.linspace(-60.0, 60.0, 7)]))
NUM_RAYS = len(RAY_OFFSETS)                      # 17
TAGS = ("wall", "target")                        # shelves are tagged "wall"
RAY_FEATURES = len(TAGS) + 2                     # [hit wall, hit target, nothing hit, dist/len]
OBS_DIM = 8 + NUM_RAYS * RAY_FEATURES            # 8 internal + 68 ray = 76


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
    """
    name: str
    side: float
    start: tuple
    targets: tuple
    shelves: tuple
    max_steps: int
    ray_length: float

    def __post_init__(self):
        half = self.side / 2
        if self.side <= 0 or self.max_steps <= 0 or self.ray_length <= 0 or not self.targets:
            raise ValueError(f"scene {self.name!r}: side, max_steps and ray_length must be "
                             "positive and there must be at least one target spot")
        for x0, z0, x1, z1 in self.shelves:
            if not (-half <= x0 < x1 <= half and -half <= z0 < z1 <= half):
                raise ValueError(f"scene {self.name!r}: shelf {(x0, z0, x1, z1)} must have "
                                 f"x_min < x_max, z_min < z_max and lie inside +-{half}")
        for what, (x, z), r in [("start", self.start, AGV_RADIUS)] + \
                [("target", t, TARGET_RADIUS) for t in self.targets]:
            if abs(x) > half - r or abs(z) > half - r:
                raise ValueError(f"scene {self.name!r}: {what} {(x, z)} is not inside the walls")
            if any(box_distance((x, z), s) < r for s in self.shelves):
                raise ValueError(f"scene {self.name!r}: {what} {(x, z)} overlaps a shelf")

    @property
    def boxes(self):
        """Every obstacle as (x_min, z_min, x_max, z_max): the four walls, then the shelves."""
        h, w = self.side / 2, WALL_THICKNESS
        walls = ((-h - w, -h - w, h + w, -h), (-h - w, h, h + w, h + w),
                 (-h - w, -h, -h, h), (h, -h, h + w, h))
        return walls + tuple(self.shelves)


def box_distance(point, box):
    """Euclidean distance from a point (x, z) to an axis-aligned box (0 inside it)."""
    dx = max(box[0] - point[0], 0.0, point[0] - box[2])
    dz = max(box[1] - point[1], 0.0, point[1] - box[3])
    return math.hypot(dx, dz)


# Start, target spots and MaxStep are the paper's (Section IV-B, IV-C). The paper gives no
# obstacle layout, so the shelves are ours: warehouse racks placed so that every straight line
# from the start to a target is blocked and the agent must plan a way around.
SIMPLE_SHELVES = ((-8.0, -5.0, -3.0, -4.0), (-0.5, -7.5, 0.5, 1.0),
                  (3.0, 2.0, 8.0, 3.0), (-7.0, 3.0, -2.0, 4.0))
COMPLEX_SHELVES = ((-18.0, -6.0, -8.0, -5.0), (-4.0, -18.0, -3.0, -4.0), (6.0, -14.0, 7.0, 8.0),
                   (-12.0, 4.0, 2.0, 5.0), (10.0, 8.0, 18.0, 9.0), (-16.0, 10.0, -10.0, 11.0),
                   (10.0, -10.0, 18.0, -9.0))
SCENES = {s.name: s for s in [
    Scene("simple_static", 20.0, (-5.0, -8.0), ((5.0, -1.5),), SIMPLE_SHELVES, 2000, 20.0),
    Scene("simple_dynamic", 20.0, (-5.0, -8.0), ((5.0, -1.5), (-8.0, -1.0)), SIMPLE_SHELVES,
          2000, 20.0),
    Scene("complex_static", 40.0, (-12.0, -16.0), ((17.0, 15.0),), COMPLEX_SHELVES, 3000, 40.0),
    Scene("complex_dynamic", 40.0, (-12.0, -16.0), ((15.0, 2.0), (15.0, -17.0), (-17.0, 15.0)),
          COMPLEX_SHELVES, 4000, 40.0),
]}


def get_scene(scene):
    """A Scene from a name in SCENES, or a Scene passed through unchanged."""
    if isinstance(scene, Scene):
        return scene
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; valid scenes: {', '.join(SCENES)}")
    return SCENES[scene]


def cast_rays(origins, angles, half, boxes, centres, radius, ray_length):
    """Exact 2-D ray casting for every env and ray at once (no loop over rays).

    origins (n, 2) ray starts inside the walls |x|, |z| <= half; angles (n, R) ray directions
    in radians from +x towards +z; boxes (K, 4) shelves shared by all envs; centres (n, 2) one
    circle per env (its target).
    Returns distance (n, R) to the first hit (inf if none within ray_length) and what was hit
    (n, R): 0 = wall, 1 = target, 2 = nothing.
    """
    dx, dz = np.cos(angles), np.sin(angles)                          # (n, R)
    # Slab method: the ray is inside a box between its last entry and its first exit.
    with np.errstate(divide="ignore", invalid="ignore"):
        ix, iz = 1.0 / dx[..., None], 1.0 / dz[..., None]             # (n, R, 1)
        tx0 = (boxes[:, 0] - origins[:, None, None, 0]) * ix          # (n, R, K)
        tx1 = (boxes[:, 2] - origins[:, None, None, 0]) * ix
        tz0 = (boxes[:, 1] - origins[:, None, None, 1]) * iz
        tz1 = (boxes[:, 3] - origins[:, None, None, 1]) * iz
    t_in = np.fmax(np.fmin(tx0, tx1), np.fmin(tz0, tz1))             # fmin/fmax skip the NaN
    t_out = np.fmin(np.fmax(tx0, tx1), np.fmax(tz0, tz1))            # of 0 * inf (ray on a face)
    t_box = np.where((t_in <= t_out) & (t_out >= 0), np.maximum(t_in, 0.0), np.inf).min(-1, initial=np.inf)
    # The walls, seen from inside: the ray leaves the square through the face it heads for.
    with np.errstate(divide="ignore"):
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
    so one `space.step` advances them all. Each decision holds the action for DECISION_PERIOD
    physics steps of PHYSICS_DT seconds, as ML-Agents' DecisionRequester does.

    Action: (num_envs, 2) floats, force along x and z as a fraction of FORCE_MAX; values outside
    [-1, 1] are clipped (the learner may sample outside; only the env clips).

    Observation: float32 (num_envs, 76), in the paper's order:
      [0:3]   agent position (x, 0.5, z)        [3:6] target position (x, 0.5, z)
      [6:8]   agent velocity (x, z)
      [8:76]  17 rays x [hit wall, hit target, nothing hit, distance / ray_length]:
              rays 0-9   (obs 8:48)  at heading + 0, 36, ..., 324 degrees (360-degree sensor)
              rays 10-16 (obs 48:76) at heading - 60, -40, ..., +60 degrees (forward sensor)
              The heading is the direction of the last non-negligible velocity (+z at start),
              angles counted from +x towards +z. Nothing hit reads [0, 0, 1, 1].

    Reward, Eq. (2): -1/MaxStep every decision; R_GOAL on the decision whose physics steps
    bring the agent to touch the target (centre distance <= 1.0), which terminates the episode.
    MaxStep decisions truncate it. A finished copy restarts at once (same-step auto-reset): the
    returned obs is the first of its new episode, info["final_obs"] holds the obs it ended in
    (for unfinished copies, the same as the returned obs) and info["_final_obs"] says which
    copies finished; info["episode"] = {"r": return, "l": length} is valid where
    info["_episode"] (the same mask) is True, as in Gymnasium's RecordEpisodeStatistics.
    """

    def __init__(self, scene, num_envs=1, seed=None):
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.scene = get_scene(scene)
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
                box = pymunk.Poly(self.space.static_body, [(ox + x0, oz + z0), (ox + x1, oz + z0),
                                                           (ox + x1, oz + z1), (ox + x0, oz + z1)],
                                   radius=CONTACT_SKIN)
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
        self.target_positions = np.zeros((n, 2))
        self.headings = np.full(n, math.pi / 2)
        self.steps = np.zeros(n, dtype=np.int64)
        self.returns = np.zeros(n)
        self.rng = np.random.default_rng(seed)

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
    @property
    def positions(self):
        return np.array([b.position for b in self.bodies]) - self.origins

    @property
    def velocities(self):
        return np.array([b.velocity for b in self.bodies])

    def _reset_copies(self, idx):
        """Put the copies in idx back at the start, at rest, and draw their targets."""
        for i in idx:
            body = self.bodies[i]
            body.position = tuple(self.origins[i] + self.scene.start)
            body.velocity = (0.0, 0.0)
            body.force = (0.0, 0.0)
        self.target_positions[idx] = self.spots[self.rng.integers(len(self.spots), size=len(idx))]
        for i in idx:
            self.target_bodies[i].position = tuple(self.origins[i] + self.target_positions[i])
        self.headings[idx] = math.pi / 2
        self.steps[idx] = 0
        self.returns[idx] = 0.0

    def reset(self, seed=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._reset_copies(np.arange(self.num_envs))
        return self._observe(np.arange(self.num_envs)), {}

    def _observe(self, idx):
        """The 76-float observations of the copies idx (the class docstring has the layout)."""
        pos, vel, goal = self.positions[idx], self.velocities[idx], self.target_positions[idx]
        n, y = len(pos), np.full((len(pos), 1), HEIGHT_Y)
        dist, kind = cast_rays(pos, self.headings[idx, None] + RAY_OFFSETS, self.scene.side / 2,
                               self.shelves, goal, TARGET_RADIUS, self.scene.ray_length)
        rays = np.zeros((n, NUM_RAYS, RAY_FEATURES))
        rays[np.arange(n)[:, None], np.arange(NUM_RAYS), kind] = 1.0   # one-hot wall/target/none
        rays[..., 3] = np.minimum(dist / self.scene.ray_length, 1.0)
        return np.concatenate([pos[:, :1], y, pos[:, 1:], goal[:, :1], y, goal[:, 1:], vel,
                               rays.reshape(n, -1)], axis=1).astype(np.float32)

    def step(self, actions):
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError("actions contain NaN or inf")
        forces = (np.clip(a, -1.0, 1.0) * FORCE_MAX).tolist()
        self._touched[:] = False
        for _ in range(DECISION_PERIOD):      # the action is held for the whole decision period
            for body, f in zip(self.bodies, forces):
                body.force = f                # pymunk clears forces after every step
            self.space.step(PHYSICS_DT)       # may call _on_touch
        touched = self._touched.copy()
        vel = self.velocities
        moving = (vel ** 2).sum(1) > HEADING_MIN_SPEED ** 2
        self.headings[moving] = np.arctan2(vel[moving, 1], vel[moving, 0])
        self.steps += 1
        reward = np.where(touched, R_GOAL, -1.0 / self.scene.max_steps)    # Eq. (2)
        self.returns += reward
        terminated = touched
        truncated = ~touched & (self.steps >= self.scene.max_steps)
        obs = self._observe(np.arange(self.num_envs))
        done = terminated | truncated
        info = {"final_obs": obs.copy(), "_final_obs": done,
                "episode": {"r": self.returns.copy(), "l": self.steps.copy()}, "_episode": done}
        if done.any():
            idx = np.flatnonzero(done)
            self._reset_copies(idx)
            obs[idx] = self._observe(idx)
        return obs, reward, terminated, truncated, info


# =============================================================================================
# Benchmark and figures
# =============================================================================================

def benchmark_env(scene, num_envs, decisions=300, seed=0):
    """Env steps per second (decisions x copies) under uniform random actions, obs included."""
    arena = AGVArena(scene, num_envs, seed=seed)
    arena.reset()
    actions = np.random.default_rng(seed).uniform(-1, 1, (decisions, num_envs, 2))
    start = time.perf_counter()
    for a in actions:
        arena.step(a)
    return decisions * num_envs / (time.perf_counter() - start)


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


def plot_scenes(out_dir="figures", seed=0):
    """figures/scene_<name>.png for every scene in SCENES: the layout and the 17 rays at start."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for scene in SCENES.values():
        arena = AGVArena(scene, seed=seed)
        obs, _ = arena.reset()
        fig, ax = plt.subplots(figsize=(5.2, 6.0))
        draw_scene(ax, scene, arena.target_positions[0])
        rays = obs[0, 8:].reshape(NUM_RAYS, RAY_FEATURES)
        for k, angle in enumerate(arena.headings[0] + RAY_OFFSETS):
            hit = int(np.argmax(rays[k, :3]))
            length = rays[k, 3] * scene.ray_length
            end = np.array(scene.start) + length * np.array([np.cos(angle), np.sin(angle)])
            ax.plot(*zip(scene.start, end), lw=0.9, color=["0.45", "red", "tab:cyan"][hit],
                    ls="-" if k < 10 else "--")
        ax.plot([], [], color="0.45", label="ray hits wall/shelf")
        ax.plot([], [], color="tab:cyan", label="ray hits nothing")
        ax.plot([], [], color="red", label="ray hits target")
        ax.set_title(f"{scene.name}: {scene.side:g} x {scene.side:g} m, MaxStep {scene.max_steps}"
                     f"\nsolid: 360-degree sensor, dashed: 120-degree forward sensor", fontsize=9)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3, fontsize=7)
        fig.tight_layout()
        paths.append(os.path.join(out_dir, f"scene_{scene.name}.png"))
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


# =============================================================================================
# Command line
# =============================================================================================

def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--scene", default="simple_static",
                        help=f"warehouse layout; one of {', '.join(SCENES)}")
    parser.add_argument("--benchmark", action="store_true",
                        help="print env steps per second at 1, 16 and 64 envs, then exit")
    parser.add_argument("--plot-scenes", action="store_true",
                        help="write figures/scene_<name>.png for every scene, then exit")
    args = parser.parse_args(argv)
    if args.scene not in SCENES:
        parser.error(f"unknown scene {args.scene!r}; valid scenes: {', '.join(SCENES)}")
    if args.plot_scenes:
        for path in plot_scenes():
            print("wrote", path)
    elif args.benchmark:
        print(f"machine: {os.cpu_count()} cores; scene {args.scene}; random actions")
        for n in (1, 16, 64):
            print(f"  env  num_envs={n:3d}: {benchmark_env(args.scene, n):9,.0f} env-steps/s")


if __name__ == "__main__":
    main()
