"""An Arbe-like imaging radar: ray casting against the posed body and a static room,
then one detection per occupied resolution cell.

Step 1 samples the visible surface with dense rays from the origin (open3d
``RaycastingScene``; first hits only, so occlusion is real). Step 2 spreads every
hit over neighbouring (u, w) cells with a Gaussian beam of ``beam_sigma_cells`` and
bins it into range x radial-velocity x u x w cells; each occupied cell whose power
passes the threshold becomes one detection placed at the cell's grid values.

Grid (measured on real mmBody): range 0.1066 m, radial velocity 0.070953369 m/s,
u = x/r 0.01578, w = z/r 0.02104, power 0.0625 dB steps. Radar frame: X right,
Y depth, Z up, radar at the origin.

Doppler sign convention: with ``doppler_sign=+1`` (the default) column 4 is the range
rate, positive for a receding surface.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..mmbody import encode_rgb

RANGE_STEP_M = 0.1066
VELOCITY_STEP_MPS = 0.070953369
U_STEP = 0.01578
W_STEP = 0.02104
POWER_STEP_DB = 0.0625
POWER_MIN_DB, POWER_MAX_DB = 88.0, 141.0
U_LIMITS = (-0.777, 0.819)   # sine of azimuth -51..+55 deg
W_LIMITS = (-0.276, 0.292)   # sine of elevation -16..+17 deg
RANGE_LIMITS_M = (2.1, 22.9)


@dataclass(frozen=True)
class RadarConfig:
    """Simulation parameters. Powers in dB; the defaults give about 400-800 body returns
    for a subject at 3.5 m and about 5000 clutter returns per frame."""

    doppler_sign: float = 1.0
    beam_sigma_cells: float = 0.7
    spread_cells: int = 1
    body_subrays: int = 3
    power_offset_db: float = 146.0
    threshold_db: float = 96.0
    power_noise_db: float = 2.0
    dropout: float = 0.15
    body_reflectivity: float = 1.0
    room_reflectivity: float = 0.06
    ghosts_per_frame: int = 4
    noise_detections: int = 60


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


def _room_mesh(rng: np.random.Generator, subject_xy: np.ndarray):
    import trimesh

    floor_z = -rng.uniform(0.9, 1.2)
    back = rng.uniform(8.0, 12.0)
    side = rng.uniform(3.5, 6.0)
    ceil = rng.uniform(1.6, 2.2)
    boxes = [
        trimesh.creation.box([2 * side, back, 0.05], trimesh.transformations.translation_matrix([0, back / 2, floor_z - 0.025])),
        trimesh.creation.box([2 * side, 0.1, ceil - floor_z], trimesh.transformations.translation_matrix([0, back, (ceil + floor_z) / 2])),
        trimesh.creation.box([0.1, back, ceil - floor_z], trimesh.transformations.translation_matrix([-side, back / 2, (ceil + floor_z) / 2])),
        trimesh.creation.box([0.1, back, ceil - floor_z], trimesh.transformations.translation_matrix([side, back / 2, (ceil + floor_z) / 2])),
        trimesh.creation.box([2 * side, back, 0.05], trimesh.transformations.translation_matrix([0, back / 2, ceil])),
    ]
    n_furniture = int(rng.integers(3, 6))
    placed = 0
    while placed < n_furniture:
        x, y = rng.uniform(-side + 0.6, side - 0.6), rng.uniform(2.5, back - 0.6)
        if np.hypot(x - subject_xy[0], y - subject_xy[1]) < 1.5:
            continue
        size = rng.uniform([0.4, 0.4, 0.4], [1.2, 1.0, 1.2])
        boxes.append(trimesh.creation.box(size, trimesh.transformations.translation_matrix([x, y, floor_z + size[2] / 2])))
        placed += 1
    room = trimesh.util.concatenate(boxes)
    return np.asarray(room.vertices, np.float32), np.asarray(room.faces, np.uint32), floor_z


class RadarSimulator:
    """Simulates frames of one sequence: a fixed room and a moving body."""

    def __init__(self, cfg: RadarConfig, rng: np.random.Generator, subject_xy: np.ndarray):
        self.cfg = cfg
        self.room_vertices, self.room_faces, self.floor_z = _room_mesh(rng, subject_xy)
        uu = np.arange(np.ceil(U_LIMITS[0] / U_STEP), np.floor(U_LIMITS[1] / U_STEP) + 1)
        ww = np.arange(np.ceil(W_LIMITS[0] / W_STEP), np.floor(W_LIMITS[1] / W_STEP) + 1)
        self._cells_u, self._cells_w = [a.ravel() for a in np.meshgrid(uu, ww, indexing="ij")]

    def simulate(self, vertices: np.ndarray, faces: np.ndarray, displacement: np.ndarray,
                 fps: float, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """One frame. vertices (V, 3) posed body, displacement (V, 3) of each vertex to the
        next frame (m). Returns ``raw`` (N, 6) in the mmBody layout plus truth arrays:
        ``is_body``, ``is_ghost`` (N,), ``surface_point`` and ``displacement`` (N, 3)."""
        import open3d as o3d

        cfg = self.cfg
        # --- rays: one jittered ray per cell over the field of view, dense ones on the body
        r_body = np.linalg.norm(vertices, axis=1)
        bu, bw = vertices[:, 0] / r_body / U_STEP, vertices[:, 2] / r_body / W_STEP
        box = (np.floor(bu.min()) - 2, np.ceil(bu.max()) + 2, np.floor(bw.min()) - 2, np.ceil(bw.max()) + 2)
        outside = ~((self._cells_u >= box[0]) & (self._cells_u <= box[1]) & (self._cells_w >= box[2]) & (self._cells_w <= box[3]))
        cu = self._cells_u[outside] + rng.uniform(-0.5, 0.5, outside.sum())
        cw = self._cells_w[outside] + rng.uniform(-0.5, 0.5, outside.sum())
        s = cfg.body_subrays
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
        dirs = np.stack([ray_u, np.sqrt(np.clip(1 - ray_u ** 2 - ray_w ** 2, 0, None)), ray_w], -1)

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(self.room_vertices), o3d.core.Tensor(self.room_faces))
        body_id = scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)),
                                      o3d.core.Tensor(faces.astype(np.uint32)))
        rays = np.concatenate([np.zeros_like(dirs), dirs], axis=1).astype(np.float32)
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = ans["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t_hit) & (t_hit >= RANGE_LIMITS_M[0]) & (t_hit <= RANGE_LIMITS_M[1])
        geom = ans["geometry_ids"].numpy()[hit]
        prim = ans["primitive_ids"].numpy()[hit].astype(np.int64)
        uv = ans["primitive_uvs"].numpy()[hit].astype(np.float64)
        normal = ans["primitive_normals"].numpy()[hit].astype(np.float64)
        d, r, area = dirs[hit], t_hit[hit], area[hit]
        pos = d * r[:, None]
        on_body = geom == body_id
        # --- true motion of each hit: the same surface point on the next mesh
        disp = np.zeros_like(pos)
        if on_body.any():
            tri = faces[prim[on_body]]
            bary = np.stack([1 - uv[on_body, 0] - uv[on_body, 1], uv[on_body, 0], uv[on_body, 1]], -1)
            disp[on_body] = np.einsum("nk,nkc->nc", bary, displacement[tri])
        v_true = cfg.doppler_sign * np.einsum("nc,nc->n", disp, d) * fps
        cos_inc = np.abs(np.einsum("nc,nc->n", normal, d))
        refl = np.where(on_body, cfg.body_reflectivity, cfg.room_reflectivity)
        speckle = rng.exponential(1.0, r.size)
        p_lin = area * refl * np.maximum(cos_inc, 0.05) * speckle / r ** 4

        # --- spread over neighbouring angle cells and bin
        hu, hw = d[:, 0] / U_STEP, d[:, 2] / W_STEP
        offs = np.arange(-cfg.spread_cells, cfg.spread_cells + 1)
        du, dw = [a.ravel() for a in np.meshgrid(offs, offs, indexing="ij")]
        cell_u = np.round(hu)[:, None] + du[None]
        cell_w = np.round(hw)[:, None] + dw[None]
        g = np.exp(-((cell_u - hu[:, None]) ** 2 + (cell_w - hw[:, None]) ** 2) / (2 * cfg.beam_sigma_cells ** 2))
        r_bin = np.round(r / RANGE_STEP_M).astype(np.int64)
        v_bin = np.round(v_true / VELOCITY_STEP_MPS).astype(np.int64)
        n_off = du.size
        key = (((np.repeat(r_bin, n_off) * 512 + (np.repeat(v_bin, n_off) + 256)) * 256
                + (cell_u.ravel().astype(np.int64) + 128)) * 128 + (cell_w.ravel().astype(np.int64) + 64))
        w = (p_lin[:, None] * g).ravel()
        uniq, inv = np.unique(key, return_inverse=True)
        P = np.bincount(inv, w)

        def wsum(x):
            return np.bincount(inv, w * np.repeat(x, n_off))

        Pv = wsum(v_true)
        Pbody = wsum(on_body.astype(np.float64))
        Ppos = np.stack([wsum(pos[:, c]) for c in range(3)], -1)
        Pdisp = np.stack([wsum(disp[:, c]) for c in range(3)], -1)
        power = 10 * np.log10(np.maximum(P, 1e-30)) + cfg.power_offset_db + rng.normal(0, cfg.power_noise_db, P.size)
        keep = (power >= cfg.threshold_db) & (rng.random(P.size) >= cfg.dropout)
        uniq, P, power = uniq[keep], P[keep], power[keep]
        Pv, Pbody, Ppos, Pdisp = Pv[keep], Pbody[keep], Ppos[keep], Pdisp[keep]
        k_w = uniq % 128 - 64
        k_u = (uniq // 128) % 256 - 128
        k_r = uniq // (128 * 256 * 512)
        xyz = grid_to_xyz(k_r, k_u, k_w)
        vel = quantise_velocity(Pv / P)
        is_body = Pbody / P > 0.5
        surface = Ppos / P[:, None]
        truth_disp = Pdisp / P[:, None]

        # --- multipath ghosts behind the body, and a few noise detections
        body_idx = np.flatnonzero(is_body)
        n_ghost = min(cfg.ghosts_per_frame, body_idx.size)
        g_idx = rng.choice(body_idx, size=n_ghost, replace=False) if n_ghost else np.zeros(0, np.int64)
        g_r = k_r[g_idx] + np.round(rng.uniform(0.5, 1.5, n_ghost) / RANGE_STEP_M).astype(np.int64)
        g_xyz = grid_to_xyz(g_r, k_u[g_idx], k_w[g_idx])
        g_pow = power[g_idx] - rng.uniform(6, 12, n_ghost)
        n_noise = cfg.noise_detections
        z_r = rng.integers(int(RANGE_LIMITS_M[0] / RANGE_STEP_M), int(15 / RANGE_STEP_M), n_noise)
        z_u = rng.integers(int(np.ceil(U_LIMITS[0] / U_STEP)), int(U_LIMITS[1] / U_STEP), n_noise)
        z_w = rng.integers(int(np.ceil(W_LIMITS[0] / W_STEP)), int(W_LIMITS[1] / W_STEP), n_noise)
        z_xyz = grid_to_xyz(z_r, z_u, z_w)
        z_pow = cfg.threshold_db + rng.exponential(2.0, n_noise)
        z_vel = quantise_velocity(rng.choice([-1, 0, 0, 0, 1], n_noise) * VELOCITY_STEP_MPS)

        xyz = np.concatenate([xyz, g_xyz, z_xyz])
        vel = np.concatenate([vel, vel[g_idx], z_vel])
        power = np.concatenate([power, g_pow, z_pow])
        power = np.clip(np.round(power / POWER_STEP_DB) * POWER_STEP_DB, POWER_MIN_DB + 0.9, POWER_MAX_DB - 0.5)
        n_det, n_extra = len(is_body), n_ghost + n_noise
        raw = np.empty((len(xyz), 6))
        raw[:, :3] = xyz.astype(np.float32)
        raw[:, 3] = encode_rgb(power_colour(power))
        raw[:, 4] = vel.astype(np.float32)
        raw[:, 5] = power.astype(np.float32)
        raw[:, 4] = np.where(raw[:, 4] == 0.0, -0.0, raw[:, 4])
        truth = {
            "is_body": np.concatenate([is_body, np.zeros(n_extra, bool)]),
            "is_ghost": np.concatenate([np.zeros(n_det, bool), np.ones(n_ghost, bool), np.zeros(n_noise, bool)]),
            "surface_point": np.concatenate([surface, g_xyz, z_xyz]),
            "displacement": np.concatenate([np.where(is_body[:, None], truth_disp, 0.0), np.zeros((n_extra, 3))]),
        }
        return {"raw": raw, **truth}
