"""An Arbe-like imaging radar: ray casting against the posed body and a static room,
then one detection per occupied resolution cell.

Step 1 samples the visible surface with dense rays from the origin (open3d
``RaycastingScene``; first hits only, so occlusion is real). Step 2 spreads every
hit over neighbouring cells with the radar's point-spread function (Gaussian in range
and Doppler bins, optionally in angle) and bins it into range x radial-velocity x u x w
cells; each occupied cell whose power passes the threshold becomes one detection
placed at the cell's grid values.

Calibrated to the real mmBody frame of ``shared/reference/mmbody_format.md`` (subject at
3.5 m; ``REAL_FRAME`` holds its numbers, ``tests/mmflow_data/synth/test_synth.py`` checks the defaults
against them on a fixed seed):

- body returns within 0.15 m of the skeleton: real 452; the defaults give about 465
  (spreading each hit over angle cells as well gives 640, too dense);
- returns per occupied (u, w) angle cell: real 452 / 104 = 4.3 (1 to 9, median about 4),
  because the radar reports several range and Doppler bins per angle cell; the defaults
  spread each hit over +-1 range and Doppler bins and not in angle, giving about 3.7
  (spreading over 3 x 3 angle cells instead gives 2.0-2.4);
- power on the 0.0625 dB grid between 88.9375 and 140.5 dB, as every real row;
- no shin or foot returns (real: 0 of 452; nothing below Z = -0.38 m at the subject's
  depth): the cause is undocumented, the default assumes an obstacle closer than the
  minimum range (``lower_body='occluded'``); 'lobe' assumes the beam's lower edge and
  'visible' sees the whole body, as the radar before this calibration did.

Grid (measured on real mmBody): range 0.1066 m, radial velocity 0.070953369 m/s,
u = x/r 0.01578, w = z/r 0.02104, power 0.0625 dB steps. Radar frame: X right,
Y depth, Z up, radar at the origin.

Doppler sign convention: with ``doppler_sign=+1`` (the default) column 4 is the range
rate, positive for a receding surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..arbe import POWER_STEP_DB, RANGE_STEP_M, U_STEP, VELOCITY_STEP_MPS, W_STEP
from ..mmbody import encode_rgb

POWER_MIN_DB, POWER_MAX_DB = 88.0, 141.0
U_LIMITS = (-0.777, 0.819)  # sine of azimuth -51..+55 deg
W_LIMITS = (-0.276, 0.292)  # sine of elevation -16..+17 deg
RANGE_LIMITS_M = (2.1, 22.9)
#: Detected power is clipped to this band (dB) inside the real data's range.
POWER_CLIP_DB = (88.9375, 140.5)  # the real data's extremes, both on the 0.0625 dB grid
#: The real frame's statistics the defaults are calibrated against (mmbody_format.md).
REAL_FRAME = {
    "subject_distance_m": 3.5,
    "body_returns_within_0.15m": 452,
    "occupied_angle_cells": 104,
    "returns_per_angle_cell": 452 / 104,
    "lower_leg_returns": 0,
    "power_min_db": 88.9375,
    "power_max_db": 140.5,
}
#: Cell key grid (range, velocity, u, w bins) and the offset that makes each index
#: non-negative: velocity bins -256..255 (+-18 m/s), u -128..127, w -64..63.
CELL_GRID_SHAPE = (1024, 512, 256, 128)
CELL_ORIGIN = (0, 256, 128, 64)
#: Incidence cosines below this are raised to it: grazing hits still return a little.
MIN_INCIDENCE_COS = 0.05
#: Why the lower legs return nothing (the real frame: no return below Z = -0.38 m at the
#: subject's depth): 'occluded' puts a static obstacle closer than the radar's minimum
#: range (so it is never reported) between the radar and the legs; 'lobe' attenuates
#: returns below an elevation by the beam's lower edge; 'visible' sees the whole body.
LOWER_BODY_CAUSES = ("occluded", "lobe", "visible")
#: The occluder stands at this share of the subject's initial distance, its top on the
#: line of sight to Z = OCCLUDED_BELOW_Z_M at the subject, its width the subject's +- 1 m.
OCCLUDER_DISTANCE_SHARE, OCCLUDED_BELOW_Z_M, OCCLUDER_HALF_WIDTH_M = 0.45, -0.38, 1.0
#: 'lobe': returns below elevation w = LOBE_EDGE_W lose LOBE_DB_PER_W dB per unit of w.
LOBE_EDGE_W, LOBE_DB_PER_W = -0.10, 600.0
#: Multipath ghosts lie this much farther than their body cell (m) and this much weaker (dB).
GHOST_DELAY_M = (0.5, 1.5)
GHOST_LOSS_DB = (6.0, 12.0)
#: Noise detections lie within this range (m), with power above threshold by an
#: exponential of this mean (dB).
NOISE_MAX_RANGE_M = 15.0
NOISE_EXCESS_DB = 2.0


@dataclass(frozen=True)
class RadarConfig:
    """Simulation parameters, calibrated to the real frame (module docstring). Powers in
    dB; a subject at 3.5 m gives about 465 body returns within 0.15 m of the skeleton."""

    doppler_sign: float = 1.0
    beam_sigma_cells: float = 0.7  # angle spread (used when spread_cells > 0)
    spread_cells: int = 0
    range_spread_bins: int = 1  # point-spread function in range: +- bins, Gaussian sigma
    range_sigma_bins: float = 0.6
    doppler_spread_bins: int = 1  # and in Doppler (micro-motion within a frame)
    doppler_sigma_bins: float = 0.6
    body_subrays: int = 3
    power_offset_db: float = 146.0
    threshold_db: float = 98.0
    power_noise_db: float = 2.0
    dropout: float = 0.5
    body_reflectivity: float = 1.0
    room_reflectivity: float = 0.06
    ghosts_per_frame: int = 4
    noise_detections: int = 60
    ideal: bool = False  # every ray hit at its exact position and velocity: no cells, ghosts or noise
    lower_body: str = "occluded"  # one of LOWER_BODY_CAUSES: why the real frame has no shin or foot returns


def grid_to_xyz(r_bin: np.ndarray, u_bin: np.ndarray, w_bin: np.ndarray) -> np.ndarray:
    """Cell grid values to radar-frame xyz (N, 3)."""
    r = r_bin * RANGE_STEP_M
    u = u_bin * U_STEP
    w = w_bin * W_STEP
    y = np.sqrt(np.clip(1.0 - u * u - w * w, 0.0, None))
    return np.stack([r * u, r * y, r * w], axis=-1)


def power_colour(power_db: np.ndarray) -> np.ndarray:
    """A jet-like colour map of power, (N, 3) uint8, as the real data's column 3 carries."""
    x = np.clip((power_db - POWER_MIN_DB) / (POWER_MAX_DB - POWER_MIN_DB), 0.0, 1.0)
    rgb = np.stack([1.5 - np.abs(4 * x - 3), 1.5 - np.abs(4 * x - 2), 1.5 - np.abs(4 * x - 1)], -1)
    return (np.clip(rgb, 0.0, 1.0) * 255).round().astype(np.uint8)


def quantise_velocity(v: np.ndarray) -> np.ndarray:
    """Quantise to the velocity bin; zeros become -0.0 as in the real data."""
    q = np.round(v / VELOCITY_STEP_MPS) * VELOCITY_STEP_MPS
    return np.where(q == 0.0, -0.0, q)


#: A unit cube's corners (x slowest, z fastest) and its 12 triangles, wound so that their
#: normals point out: trimesh's box, whose meshes this module built before (the same
#: vertex and face order keeps every synthetic frame bit for bit as it was).
UNIT_BOX_CORNERS = np.array(
    [[0, 0, 0], [0, 0, 1], [0, 1, 0], [0, 1, 1], [1, 0, 0], [1, 0, 1], [1, 1, 0], [1, 1, 1]], np.float64
)
UNIT_BOX_FACES = np.array(
    [[1, 3, 0], [4, 1, 0], [0, 3, 2], [2, 4, 0], [1, 7, 3], [5, 1, 4], [5, 7, 1], [3, 7, 2], [6, 4, 2], [2, 7, 6],
     [6, 5, 4], [7, 5, 6]],
    np.int64,
)  # fmt: skip


def box_mesh(size_m, centre_m) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box of edge lengths ``size_m`` (3,) about ``centre_m`` (3,): its
    vertices (8, 3) and triangles (12, 3)."""
    return (UNIT_BOX_CORNERS - 0.5) * np.asarray(size_m, np.float64) + np.asarray(centre_m, np.float64), UNIT_BOX_FACES


def concatenate_meshes(meshes: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """One mesh of several (vertices, faces): vertices stacked in order, each mesh's face
    indices offset by the vertices before it."""
    offsets = np.cumsum([0] + [len(v) for v, _ in meshes[:-1]])
    return np.concatenate([v for v, _ in meshes]), np.concatenate([f + o for (_, f), o in zip(meshes, offsets)])


def _occluder(subject_xy: np.ndarray, floor_z: float) -> tuple[np.ndarray, np.ndarray]:
    """The static obstacle of lower_body='occluded' (a box), closer than the minimum range
    so that it blocks rays but is never itself reported."""
    y = min(OCCLUDER_DISTANCE_SHARE * subject_xy[1], RANGE_LIMITS_M[0] - 0.3)
    top = OCCLUDED_BELOW_Z_M * y / subject_xy[1]
    size = [2 * OCCLUDER_HALF_WIDTH_M * y / subject_xy[1] + 0.2, 0.05, top - floor_z]
    centre = [subject_xy[0] * y / subject_xy[1], y, (top + floor_z) / 2]
    return box_mesh(size, centre)


def _room_mesh(rng: np.random.Generator, subject_xy: np.ndarray, lower_body: str = "visible"):
    """The room's vertices (V, 3) float32, triangles (F, 3) uint32 and floor height (m):
    floor, back wall, side walls, ceiling, 3-5 pieces of furniture away from the subject
    and, for lower_body='occluded', the occluder."""
    floor_z = -rng.uniform(0.9, 1.2)
    back = rng.uniform(8.0, 12.0)
    side = rng.uniform(3.5, 6.0)
    ceil = rng.uniform(1.6, 2.2)
    boxes = [
        box_mesh([2 * side, back, 0.05], [0, back / 2, floor_z - 0.025]),
        box_mesh([2 * side, 0.1, ceil - floor_z], [0, back, (ceil + floor_z) / 2]),
        box_mesh([0.1, back, ceil - floor_z], [-side, back / 2, (ceil + floor_z) / 2]),
        box_mesh([0.1, back, ceil - floor_z], [side, back / 2, (ceil + floor_z) / 2]),
        box_mesh([2 * side, back, 0.05], [0, back / 2, ceil]),
    ]
    n_furniture = int(rng.integers(3, 6))
    placed = 0
    while placed < n_furniture:
        x, y = rng.uniform(-side + 0.6, side - 0.6), rng.uniform(2.5, back - 0.6)
        if np.hypot(x - subject_xy[0], y - subject_xy[1]) < 1.5:
            continue
        size = rng.uniform([0.4, 0.4, 0.4], [1.2, 1.0, 1.2])
        boxes.append(box_mesh(size, [x, y, floor_z + size[2] / 2]))
        placed += 1
    if lower_body == "occluded":
        boxes.append(_occluder(subject_xy, floor_z))
    vertices, faces = concatenate_meshes(boxes)
    return vertices.astype(np.float32), faces.astype(np.uint32), floor_z


class RadarSimulator:
    """Simulates frames of one sequence: a fixed room and a moving body."""

    def __init__(self, cfg: RadarConfig, rng: np.random.Generator, subject_xy: np.ndarray):
        if cfg.lower_body not in LOWER_BODY_CAUSES:
            raise ValueError(f"lower_body {cfg.lower_body!r}: expected one of {', '.join(LOWER_BODY_CAUSES)}")
        self.cfg = cfg
        self.room_vertices, self.room_faces, self.floor_z = _room_mesh(rng, subject_xy, cfg.lower_body)
        uu = np.arange(np.ceil(U_LIMITS[0] / U_STEP), np.floor(U_LIMITS[1] / U_STEP) + 1)
        ww = np.arange(np.ceil(W_LIMITS[0] / W_STEP), np.floor(W_LIMITS[1] / W_STEP) + 1)
        self._cells_u, self._cells_w = [a.ravel() for a in np.meshgrid(uu, ww, indexing="ij")]

    def simulate(
        self, vertices: np.ndarray, faces: np.ndarray, displacement: np.ndarray, fps: float, rng: np.random.Generator
    ) -> dict[str, np.ndarray]:
        """One frame. vertices (V, 3) posed body, displacement (V, 3) of each vertex to the
        next frame (m). Returns ``raw`` (N, 6) in the mmBody layout plus truth arrays:
        ``is_body``, ``is_ghost`` (N,), ``surface_point`` and ``displacement`` (N, 3)."""
        dirs, area = self._rays(vertices, rng)
        hits = self._cast(dirs, area, vertices, faces)
        disp = hits.true_displacement(faces, displacement)
        v_true = self.cfg.doppler_sign * np.einsum("nc,nc->n", disp, hits.dirs) * fps
        if self.cfg.ideal:
            return _assemble(
                _ideal_cells(hits, disp, v_true, self._hit_power(hits, rng), self.cfg),
                {"n_ghost": 0, "n_noise": 0, "xyz": np.zeros((0, 3)), "velocity": np.zeros(0), "power": np.zeros(0)},
                quantise=False,
            )
        cells = self._bin(hits, disp, v_true, self._hit_power(hits, rng), rng)
        extras = self._extras(cells, rng)
        return _assemble(cells, extras)

    def _rays(self, vertices: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Ray directions (R, 3) and the solid angle of each in cells (R,): one jittered
        ray per cell over the field of view, ``body_subrays``² per cell around the body."""
        r_body = np.linalg.norm(vertices, axis=1)
        bu, bw = vertices[:, 0] / r_body / U_STEP, vertices[:, 2] / r_body / W_STEP
        box = (np.floor(bu.min()) - 2, np.ceil(bu.max()) + 2, np.floor(bw.min()) - 2, np.ceil(bw.max()) + 2)
        outside = ~(
            (self._cells_u >= box[0])
            & (self._cells_u <= box[1])
            & (self._cells_w >= box[2])
            & (self._cells_w <= box[3])
        )
        cu = self._cells_u[outside] + rng.uniform(-0.5, 0.5, outside.sum())
        cw = self._cells_w[outside] + rng.uniform(-0.5, 0.5, outside.sum())
        s = self.cfg.body_subrays
        sub = (np.arange(s) + 0.5) / s - 0.5
        fu, fw = np.meshgrid(np.arange(box[0], box[1] + 1), np.arange(box[2], box[3] + 1), indexing="ij")
        fu = (fu.ravel()[:, None, None] + sub[None, :, None] + 0 * sub[None, None, :]).ravel()
        fw = (fw.ravel()[:, None, None] + 0 * sub[None, :, None] + sub[None, None, :]).ravel()
        jitter = 0.5 / s
        fu = fu + rng.uniform(-jitter, jitter, fu.size)
        fw = fw + rng.uniform(-jitter, jitter, fw.size)
        ray_u = np.concatenate([cu, fu]) * U_STEP
        ray_w = np.concatenate([cw, fw]) * W_STEP
        area = np.concatenate([np.ones(cu.size), np.full(fu.size, 1.0 / (s * s))])
        return np.stack([ray_u, np.sqrt(np.clip(1 - ray_u**2 - ray_w**2, 0, None)), ray_w], -1), area

    def _cast(self, dirs: np.ndarray, area: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> "Hits":
        """First hits of the rays on the room and the body (open3d), within the range limits."""
        # deferred: loads open3d (3.1 s to import), which mmflow's other commands do not need
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(self.room_vertices), o3d.core.Tensor(self.room_faces))
        body_id = scene.add_triangles(
            o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
        )
        rays = np.concatenate([np.zeros_like(dirs), dirs], axis=1).astype(np.float32)
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = ans["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t_hit) & (t_hit >= RANGE_LIMITS_M[0]) & (t_hit <= RANGE_LIMITS_M[1])
        return Hits(
            dirs=dirs[hit],
            range_m=t_hit[hit],
            area=area[hit],
            on_body=ans["geometry_ids"].numpy()[hit] == body_id,
            primitive=ans["primitive_ids"].numpy()[hit].astype(np.int64),
            uv=ans["primitive_uvs"].numpy()[hit].astype(np.float64),
            normal=ans["primitive_normals"].numpy()[hit].astype(np.float64),
        )

    def _hit_power(self, hits: "Hits", rng: np.random.Generator) -> np.ndarray:
        """Linear received power of each hit (H,): area x reflectivity x incidence x speckle / r^4."""
        cfg = self.cfg
        cos_inc = np.abs(np.einsum("nc,nc->n", hits.normal, hits.dirs))
        refl = np.where(hits.on_body, cfg.body_reflectivity, cfg.room_reflectivity)
        speckle = rng.exponential(1.0, hits.range_m.size)
        p = hits.area * refl * np.maximum(cos_inc, MIN_INCIDENCE_COS) * speckle / hits.range_m**4
        if cfg.lower_body == "lobe":
            p = p * 10 ** (-LOBE_DB_PER_W * np.maximum(0.0, LOBE_EDGE_W - hits.dirs[:, 2]) / 10)
        return p

    def _bin(
        self, hits: "Hits", disp: np.ndarray, v_true: np.ndarray, p_lin: np.ndarray, rng: np.random.Generator
    ) -> "Cells":
        """Spread each hit over neighbouring cells with the radar's point-spread function
        (Gaussian in angle, range and Doppler bins), sum powers per range x velocity x u x
        w cell, and keep the cells above threshold (minus dropout); each kept cell
        carries the power-weighted mean velocity, body share, surface point and
        displacement of its hits."""
        cfg = self.cfg
        d, r = hits.dirs, hits.range_m
        centre = np.stack([r / RANGE_STEP_M, v_true / VELOCITY_STEP_MPS, d[:, 0] / U_STEP, d[:, 2] / W_STEP], 1)
        spreads = (cfg.range_spread_bins, cfg.doppler_spread_bins, cfg.spread_cells, cfg.spread_cells)
        sigmas = (cfg.range_sigma_bins, cfg.doppler_sigma_bins, cfg.beam_sigma_cells, cfg.beam_sigma_cells)
        offsets = np.stack([a.ravel() for a in np.meshgrid(*(np.arange(-n, n + 1) for n in spreads), indexing="ij")], 1)
        n_off = len(offsets)
        cells = np.round(centre)[:, None, :] + offsets[None]  # (H, n_off, 4)
        spread_dims = [i for i, n in enumerate(spreads) if n > 0]  # a dimension without spread is plain binning
        z = (cells[..., spread_dims] - centre[:, None, spread_dims]) / np.array(sigmas)[spread_dims]
        g = np.exp(-(z**2).sum(-1) / 2)
        idx = cells.reshape(-1, 4).astype(np.int64) + np.array(CELL_ORIGIN)
        key = np.ravel_multi_index(tuple(idx.T), CELL_GRID_SHAPE)
        w = (p_lin[:, None] * g).ravel()
        uniq, inv = np.unique(key, return_inverse=True)
        P = np.bincount(inv, w)

        def mean(x):  # power-weighted mean per cell of a per-hit quantity
            return np.bincount(inv, w * np.repeat(x, n_off)) / P

        pos = d * r[:, None]
        v_mean, body = mean(v_true), mean(hits.on_body.astype(np.float64))
        surface = np.stack([mean(pos[:, c]) for c in range(3)], -1)
        truth_disp = np.stack([mean(disp[:, c]) for c in range(3)], -1)
        power = 10 * np.log10(np.maximum(P, 1e-30)) + cfg.power_offset_db + rng.normal(0, cfg.power_noise_db, P.size)
        keep = (power >= cfg.threshold_db) & (rng.random(P.size) >= cfg.dropout)
        k_r, _, k_u, k_w = np.unravel_index(uniq[keep], CELL_GRID_SHAPE)
        k_u, k_w = k_u - CELL_ORIGIN[2], k_w - CELL_ORIGIN[3]
        return Cells(
            r=k_r,
            u=k_u,
            w=k_w,
            xyz=grid_to_xyz(k_r, k_u, k_w),
            velocity=quantise_velocity(v_mean[keep]),
            power=power[keep],
            is_body=body[keep] > 0.5,
            surface=surface[keep],
            displacement=truth_disp[keep],
        )

    def _extras(self, cells: "Cells", rng: np.random.Generator) -> dict:
        """Multipath ghosts behind body cells, and a few noise detections in the field of view."""
        cfg = self.cfg
        body_idx = np.flatnonzero(cells.is_body)
        n_ghost = min(cfg.ghosts_per_frame, body_idx.size)
        g_idx = rng.choice(body_idx, size=n_ghost, replace=False) if n_ghost else np.zeros(0, np.int64)
        g_r = cells.r[g_idx] + np.round(rng.uniform(*GHOST_DELAY_M, n_ghost) / RANGE_STEP_M).astype(np.int64)
        g_xyz = grid_to_xyz(g_r, cells.u[g_idx], cells.w[g_idx])
        g_pow = cells.power[g_idx] - rng.uniform(*GHOST_LOSS_DB, n_ghost)
        n_noise = cfg.noise_detections
        z_r = rng.integers(int(RANGE_LIMITS_M[0] / RANGE_STEP_M), int(NOISE_MAX_RANGE_M / RANGE_STEP_M), n_noise)
        z_u = rng.integers(int(np.ceil(U_LIMITS[0] / U_STEP)), int(U_LIMITS[1] / U_STEP), n_noise)
        z_w = rng.integers(int(np.ceil(W_LIMITS[0] / W_STEP)), int(W_LIMITS[1] / W_STEP), n_noise)
        z_xyz = grid_to_xyz(z_r, z_u, z_w)
        z_pow = cfg.threshold_db + rng.exponential(NOISE_EXCESS_DB, n_noise)
        z_vel = quantise_velocity(rng.choice([-1, 0, 0, 0, 1], n_noise) * VELOCITY_STEP_MPS)
        return {
            "n_ghost": n_ghost,
            "n_noise": n_noise,
            "xyz": np.concatenate([g_xyz, z_xyz]),
            "velocity": np.concatenate([cells.velocity[g_idx], z_vel]),
            "power": np.concatenate([g_pow, z_pow]),
        }


@dataclass(frozen=True)
class Hits:
    """Ray hits (H rows): unit direction (H, 3), range (H,) m, solid angle in cells (H,),
    on the body (H,), the hit triangle (H,) with its barycentric uv (H, 2) and normal (H, 3)."""

    dirs: np.ndarray
    range_m: np.ndarray
    area: np.ndarray
    on_body: np.ndarray
    primitive: np.ndarray
    uv: np.ndarray
    normal: np.ndarray

    def true_displacement(self, faces: np.ndarray, vertex_displacement: np.ndarray) -> np.ndarray:
        """(H, 3): the same surface point on the next mesh minus this one (0 off the body)."""
        disp = np.zeros_like(self.dirs)
        if self.on_body.any():
            tri = faces[self.primitive[self.on_body]]
            uv = self.uv[self.on_body]
            bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], -1)
            disp[self.on_body] = np.einsum("nk,nkc->nc", bary, vertex_displacement[tri])
        return disp


@dataclass(frozen=True)
class Cells:
    """Detections from occupied cells (D rows): grid indices r, u, w (D,), xyz (D, 3),
    quantised velocity (D,), power (D,) dB, is_body (D,), and the truth: the mean surface
    point (D, 3) and its displacement to the next frame (D, 3)."""

    r: np.ndarray
    u: np.ndarray
    w: np.ndarray
    xyz: np.ndarray
    velocity: np.ndarray
    power: np.ndarray
    is_body: np.ndarray
    surface: np.ndarray
    displacement: np.ndarray


def _ideal_cells(hits: Hits, disp: np.ndarray, v_true: np.ndarray, p_lin: np.ndarray, cfg: RadarConfig) -> Cells:
    """Every ray hit as a detection at its exact position and radial velocity (the
    information-headroom radar): no resolution cells, no quantisation, no dropout."""
    pos = hits.dirs * hits.range_m[:, None]
    power = 10 * np.log10(np.maximum(p_lin, 1e-30)) + cfg.power_offset_db
    empty = np.zeros(len(pos), np.int64)
    return Cells(
        r=empty,
        u=empty,
        w=empty,
        xyz=pos,
        velocity=v_true,
        power=power,
        is_body=hits.on_body,
        surface=pos,
        displacement=disp,
    )


def _assemble(cells: Cells, extras: dict, quantise: bool = True) -> dict[str, np.ndarray]:
    """The raw (N, 6) rows in the mmBody layout (float32 values in float64, packed colour,
    -0.0 zero velocities, power on its grid unless ``quantise`` is False) and the truth arrays."""
    n_det, n_ghost, n_noise = len(cells.is_body), extras["n_ghost"], extras["n_noise"]
    n_extra = n_ghost + n_noise
    xyz = np.concatenate([cells.xyz, extras["xyz"]])
    vel = np.concatenate([cells.velocity, extras["velocity"]])
    power = np.concatenate([cells.power, extras["power"]])
    if quantise:
        power = np.round(power / POWER_STEP_DB) * POWER_STEP_DB
    power = np.clip(power, *POWER_CLIP_DB)
    raw = np.empty((len(xyz), 6))
    raw[:, :3] = xyz.astype(np.float32)
    raw[:, 3] = encode_rgb(power_colour(power))
    raw[:, 4] = vel.astype(np.float32)
    raw[:, 5] = power.astype(np.float32)
    raw[:, 4] = np.where(raw[:, 4] == 0.0, -0.0, raw[:, 4])
    return {
        "raw": raw,
        "is_body": np.concatenate([cells.is_body, np.zeros(n_extra, bool)]),
        "is_ghost": np.concatenate([np.zeros(n_det, bool), np.ones(n_ghost, bool), np.zeros(n_noise, bool)]),
        "surface_point": np.concatenate([cells.surface, extras["xyz"]]),
        "displacement": np.concatenate(
            [np.where(cells.is_body[:, None], cells.displacement, 0.0), np.zeros((n_extra, 3))]
        ),
    }
