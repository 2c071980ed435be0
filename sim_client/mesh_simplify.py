"""Simplified render meshes for a compiled MuJoCo model.

LIBERO scenes carry ~300k visual mesh triangles (a 12 cm bowl alone has 42k), and on a
software rasteriser the frame time follows the triangle count. This module decimates
every mesh that a renderer shows with quadric edge collapse (fast-simplification) and
writes the result into a *copy* of the compiled model, which is then only used for
drawing: geometry comes from the physics model's MjData, so physics never sees it.

A mesh is read from the compiled model (`mesh_vert`, `mesh_face`), so `.stl`, `.obj`
and `.msh` sources are treated alike. Each kept triangle keeps the normal and texture
coordinate indices of the original triangle it came from: shading stays smooth and
textures stay put even where the geometry is coarse. Results are cached on disk
(`.npz`, no pickle) keyed by a hash of the source mesh and the settings.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

try:
    import fast_simplification
except ImportError:  # reported when a simplified model is asked for
    fast_simplification = None

# Bump when the algorithm changes so stale cache entries are never reused.
ALGORITHM_VERSION = 1


@dataclass(frozen=True)
class SimplifyConfig:
    """How coarse the render meshes become.

    edge_m: target triangle side in metres; a mesh keeps about area / edge_m**2
        triangles (quadric collapse then spends them where the shape needs them).
    min_faces: no mesh goes below this many triangles (small knobs and handles).
    weld_tol_m: vertices closer than this are merged before decimation (many .obj
        meshes store three private vertices per triangle).
    """

    edge_m: float = 0.012
    min_faces: int = 48
    weld_tol_m: float = 1e-6

    def __post_init__(self) -> None:
        if not self.edge_m > 0:
            raise ValueError(f"edge_m must be > 0, got {self.edge_m}")
        if self.min_faces < 4:
            raise ValueError(f"min_faces must be >= 4, got {self.min_faces}")
        if not self.weld_tol_m > 0:
            raise ValueError(f"weld_tol_m must be > 0, got {self.weld_tol_m}")


@dataclass(frozen=True)
class SimplifiedMesh:
    vert: np.ndarray        # (V', 3) float32, in the mesh's own frame
    face: np.ndarray        # (F', 3) int32 indices into vert
    source_face: np.ndarray  # (F',) int32: which original triangle each one came from


@dataclass(frozen=True)
class SimplifyStats:
    meshes: int          # meshes simplified (shown by a visible geom)
    faces_before: int    # triangles drawn per frame before (counting mesh reuse)
    faces_after: int
    cache_hits: int
    seconds: float


def default_cache_dir() -> Path:
    env = os.environ.get("TAIL_RENDER_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "tail" / "render_meshes"


def target_faces(vert: np.ndarray, face: np.ndarray, cfg: SimplifyConfig) -> int:
    """About area / edge**2 triangles, clamped to [min_faces, original count]."""
    a = vert[face[:, 1]] - vert[face[:, 0]]
    b = vert[face[:, 2]] - vert[face[:, 0]]
    area = 0.5 * float(np.linalg.norm(np.cross(a, b), axis=1).sum())
    return int(np.clip(round(area / cfg.edge_m**2), cfg.min_faces, len(face)))


def simplify_mesh(vert: np.ndarray, face: np.ndarray, target: int, weld_tol_m: float) -> SimplifiedMesh:
    """Decimate one triangle mesh to about `target` triangles."""
    if fast_simplification is None:
        raise RuntimeError("fast render needs the 'fast-simplification' package: pip install fast-simplification")
    # Weld coincident vertices so edges are shared and can collapse.
    quantised = np.round(vert.astype(np.float64) / weld_tol_m).astype(np.int64)
    _, first, welded = np.unique(quantised, axis=0, return_index=True, return_inverse=True)
    welded = welded.reshape(-1)
    points = vert[first].astype(np.float64)
    tris = welded[face].astype(np.int32)
    if target >= len(face):
        return SimplifiedMesh(points.astype(np.float32), tris, np.arange(len(face), dtype=np.int32))
    _, _, collapses = fast_simplification.simplify(points, tris, target_count=target, return_collapses=True)
    new_points, _, mapping = fast_simplification.replay_simplification(points, tris, collapses)
    # A triangle survives when its three corners still map to distinct vertices; keep the
    # first original triangle of each surviving corner triple (edge collapse keeps faces,
    # it only renames their corners).
    mapped = mapping[tris]
    alive = (mapped >= 0).all(axis=1)
    alive &= (mapped[:, 0] != mapped[:, 1]) & (mapped[:, 1] != mapped[:, 2]) & (mapped[:, 0] != mapped[:, 2])
    index = np.flatnonzero(alive)
    _, unique_pos = np.unique(np.sort(mapped[index], axis=1), axis=0, return_index=True)
    index = index[np.sort(unique_pos)]
    return SimplifiedMesh(new_points.astype(np.float32), mapped[index].astype(np.int32), index.astype(np.int32))


def _cache_key(vert: np.ndarray, face: np.ndarray, target: int, cfg: SimplifyConfig) -> str:
    h = hashlib.sha256()
    h.update(f"v{ALGORITHM_VERSION} target={target} weld={cfg.weld_tol_m!r}".encode())
    h.update(np.ascontiguousarray(vert, dtype=np.float32).tobytes())
    h.update(np.ascontiguousarray(face, dtype=np.int32).tobytes())
    return h.hexdigest()[:32]


def cached_simplify(vert: np.ndarray, face: np.ndarray, cfg: SimplifyConfig,
                    cache_dir: Path | None) -> tuple[SimplifiedMesh, bool]:
    """simplify_mesh through an on-disk cache; returns (mesh, was_cached)."""
    target = target_faces(vert, face, cfg)
    path = None
    if cache_dir is not None:
        path = cache_dir / f"{_cache_key(vert, face, target, cfg)}.npz"
        if path.exists():
            try:
                with np.load(path, allow_pickle=False) as z:
                    return SimplifiedMesh(z["vert"], z["face"], z["source_face"]), True
            except (OSError, ValueError, KeyError):
                pass  # unreadable entry: recompute and overwrite
    mesh = simplify_mesh(vert, face, target, cfg.weld_tol_m)
    if path is not None:
        try:
            cache_dir.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=cache_dir, suffix=".tmp.npz")
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, vert=mesh.vert, face=mesh.face, source_face=mesh.source_face)
            os.replace(tmp, path)  # atomic: parallel workers never read half a file
        except OSError:
            pass  # a read-only cache only costs time
    return mesh, False


def visible_meshes(model: mujoco.MjModel, geom_groups: tuple[int, ...]) -> dict[int, int]:
    """mesh id -> number of visible geoms drawing it (group shown and alpha > 0)."""
    uses: dict[int, int] = {}
    for g in range(model.ngeom):
        if (model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and int(model.geom_group[g]) in geom_groups
                and model.geom_rgba[g, 3] > 0):
            mesh_id = int(model.geom_dataid[g])
            uses[mesh_id] = uses.get(mesh_id, 0) + 1
    return uses


def write_mesh(render_model: mujoco.MjModel, source: mujoco.MjModel, mesh_id: int, mesh: SimplifiedMesh) -> None:
    """Overwrite mesh `mesh_id` of render_model in place (it only ever shrinks)."""
    nv, nf = len(mesh.vert), len(mesh.face)
    if nv > source.mesh_vertnum[mesh_id] or nf > source.mesh_facenum[mesh_id]:
        raise ValueError(f"simplified mesh {mesh_id} is larger than its source")
    vert_adr, face_adr = int(source.mesh_vertadr[mesh_id]), int(source.mesh_faceadr[mesh_id])
    kept = face_adr + mesh.source_face
    # mesh_vertnum stays as it is: the unused tail of the vertex block is never indexed.
    render_model.mesh_vert[vert_adr:vert_adr + nv] = mesh.vert
    render_model.mesh_face[face_adr:face_adr + nf] = mesh.face
    # Corner normals / texture coordinates of the original triangle: smooth shading and
    # textures survive the decimation.
    render_model.mesh_facenormal[face_adr:face_adr + nf] = source.mesh_facenormal[kept]
    if source.mesh_texcoordadr[mesh_id] >= 0:
        render_model.mesh_facetexcoord[face_adr:face_adr + nf] = source.mesh_facetexcoord[kept]
    render_model.mesh_facenum[mesh_id] = nf


def simplified_render_model(model: mujoco.MjModel, cfg: SimplifyConfig, geom_groups: tuple[int, ...],
                            cache_dir: Path | None) -> tuple[mujoco.MjModel, SimplifyStats]:
    """A copy of `model` whose visible meshes are simplified; `model` is untouched."""
    import time

    start = time.perf_counter()
    render_model = model.__copy__()
    uses = visible_meshes(model, geom_groups)
    before = after = hits = 0
    for mesh_id, count in uses.items():
        va, vn = int(model.mesh_vertadr[mesh_id]), int(model.mesh_vertnum[mesh_id])
        fa, fn = int(model.mesh_faceadr[mesh_id]), int(model.mesh_facenum[mesh_id])
        mesh, hit = cached_simplify(model.mesh_vert[va:va + vn], model.mesh_face[fa:fa + fn], cfg, cache_dir)
        write_mesh(render_model, model, mesh_id, mesh)
        before += fn * count
        after += len(mesh.face) * count
        hits += int(hit)
    return render_model, SimplifyStats(len(uses), before, after, hits, time.perf_counter() - start)
