"""Simplified render meshes for a compiled MuJoCo model.

LIBERO scenes carry ~300k visual mesh triangles (a 12 cm bowl alone has 42k), and on a
software rasteriser the frame time follows the triangle count. This module decimates
every mesh that a renderer shows with quadric edge collapse (fast-simplification) and
writes the result into a *copy* of the compiled model, which is then only used for
drawing: geometry comes from the physics model's MjData, so physics never sees it.

A mesh is read from the compiled model (`mesh_vert`, `mesh_face`, texture coordinates),
so `.stl`, `.obj` and `.msh` sources are treated alike. Corners are welded where their
positions (and, for meshes drawn with a texture, texture coordinates) agree, so UV seams
become borders that the decimation keeps; every new vertex takes the texture coordinate
of the nearest original vertex merged into it, and normals are recomputed with a crease
angle (smooth across gentle bends, sharp at real edges). Results are cached on disk
(`.npz`, no pickle) keyed by a hash of the source mesh and the settings.
"""
from __future__ import annotations

import hashlib
import io
import os
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from toolbox.files import atomic_write_bytes

try:
    import fast_simplification
except ImportError:  # reported when a simplified model is asked for
    fast_simplification = None

# Bump when the algorithm changes so stale cache entries are never reused.
ALGORITHM_VERSION = 4


@dataclass(frozen=True)
class SimplifyConfig:
    """How coarse the render meshes become.

    edge_m: target triangle side in metres; a mesh keeps about area / edge_m**2
        triangles (quadric collapse then spends them where the shape needs them).
    min_fraction: ...but at least this fraction of its triangles: curved silhouettes
        (a 12 cm bowl) need more than their area alone asks for.
    max_fraction: ...and at most this fraction (or `uncapped_faces`, if more): large,
        mostly flat meshes (a kitchen's walls) would otherwise keep everything, while
        small detailed ones (a stove's burner rings) keep what their area asks for.
    min_faces: no mesh goes below this many triangles (small knobs and handles).
    weld_tol_m: vertices closer than this are merged before decimation (many .obj
        meshes store three private vertices per triangle).
    """

    edge_m: float = 0.012
    min_fraction: float = 0.05
    max_fraction: float = 0.1
    uncapped_faces: int = 1000
    min_faces: int = 48
    weld_tol_m: float = 1e-6

    def __post_init__(self) -> None:
        if not self.edge_m > 0:
            raise ValueError(f"edge_m must be > 0, got {self.edge_m}")
        if not 0 <= self.min_fraction <= self.max_fraction <= 1:
            raise ValueError(f"need 0 <= min_fraction <= max_fraction <= 1, got {self.min_fraction}, {self.max_fraction}")
        if self.min_faces < 4:
            raise ValueError(f"min_faces must be >= 4, got {self.min_faces}")
        if not self.weld_tol_m > 0:
            raise ValueError(f"weld_tol_m must be > 0, got {self.weld_tol_m}")


@dataclass(frozen=True)
class MeshData:
    """One triangle mesh as MuJoCo compiles it: positions, normals and texture
    coordinates each with their own per-corner index (texcoord arrays may be empty)."""

    vert: np.ndarray         # (V, 3) float32, in the mesh's own frame
    face: np.ndarray         # (F, 3) int32 into vert
    normal: np.ndarray       # (N, 3) float32
    facenormal: np.ndarray   # (F, 3) int32 into normal
    texcoord: np.ndarray     # (T, 2) float32, T may be 0
    facetexcoord: np.ndarray  # (F, 3) int32 into texcoord, or (0, 3)

    @classmethod
    def from_model(cls, model: mujoco.MjModel, mesh_id: int) -> "MeshData":
        va, vn = int(model.mesh_vertadr[mesh_id]), int(model.mesh_vertnum[mesh_id])
        fa, fn = int(model.mesh_faceadr[mesh_id]), int(model.mesh_facenum[mesh_id])
        na, nn = int(model.mesh_normaladr[mesh_id]), int(model.mesh_normalnum[mesh_id])
        ta, tn = int(model.mesh_texcoordadr[mesh_id]), int(model.mesh_texcoordnum[mesh_id])
        has_tex = ta >= 0 and tn > 0
        return cls(
            vert=model.mesh_vert[va:va + vn], face=model.mesh_face[fa:fa + fn],
            normal=model.mesh_normal[na:na + nn], facenormal=model.mesh_facenormal[fa:fa + fn],
            texcoord=model.mesh_texcoord[ta:ta + tn] if has_tex else np.zeros((0, 2), np.float32),
            facetexcoord=model.mesh_facetexcoord[fa:fa + fn] if has_tex else np.zeros((0, 3), np.int32))

    @property
    def textured(self) -> bool:
        return len(self.texcoord) > 0

    def digest(self) -> bytes:
        h = hashlib.sha256()
        for a in (self.vert, self.face, self.normal, self.facenormal, self.texcoord, self.facetexcoord):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.digest()


@dataclass(frozen=True)
class SimplifiedMesh:
    """Positions and texture coordinates share vertex indices (`face`); normals are per
    corner (`facenormal`), so creases stay sharp and curved parts stay smooth."""

    vert: np.ndarray        # (V', 3) float32
    texcoord: np.ndarray    # (V', 2) float32, or (0, 2) when the mesh is drawn untextured
    face: np.ndarray        # (F', 3) int32 into vert and texcoord
    normal: np.ndarray      # (N', 3) float32
    facenormal: np.ndarray  # (F', 3) int32 into normal


@dataclass(frozen=True)
class SimplifyStats:
    meshes: int          # meshes shown by a visible geom
    kept: int            # of those, left as they were (too small, or no gain)
    faces_before: int    # triangles drawn per frame before (counting mesh reuse)
    faces_after: int
    cache_hits: int
    seconds: float


def default_cache_dir() -> Path:
    env = os.environ.get("TAIL_RENDER_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "tail" / "render_meshes"


def target_faces(mesh: MeshData, cfg: SimplifyConfig) -> int:
    """area / edge**2 triangles, clamped to [min_fraction, max_fraction] of the mesh's
    triangles (the upper bound at least uncapped_faces), then to [min_faces, faces]."""
    v, f = mesh.vert, mesh.face
    area = 0.5 * float(np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())
    upper = max(cfg.max_fraction * len(f), cfg.uncapped_faces)
    wanted = np.clip(area / cfg.edge_m**2, cfg.min_fraction * len(f), upper)
    return int(np.clip(round(wanted), cfg.min_faces, len(f)))


def _weld_corners(mesh: MeshData, textured: bool, weld_tol_m: float):
    """Merge triangle corners at the same position (and, when textured, the same texture
    coordinate, so UV seams become borders that the decimation keeps intact).

    Normals are ignored here: many LIBERO meshes store one normal per triangle, which
    would leave nothing to merge; they are recomputed after decimation instead."""
    pos = mesh.vert[mesh.face].reshape(-1, 3).astype(np.float64)
    parts = [np.round(pos / weld_tol_m)]
    uv = np.zeros((0, 2))
    if textured:
        uv = mesh.texcoord[mesh.facetexcoord].reshape(-1, 2).astype(np.float64)
        parts.append(np.round(uv * 1e5))
    key = np.concatenate(parts, axis=1).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    tris = inverse.reshape(-1, 3).astype(np.int32)
    good = (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])
    return pos[first], (uv[first] if textured else uv), tris[good]


def crease_normals(vert: np.ndarray, face: np.ndarray, crease_deg: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
    """Per-corner normals: the area-weighted mean of the normals of the triangles around
    the corner's vertex that bend less than `crease_deg` from the corner's own triangle.
    Returns (normals (N, 3), facenormal (F, 3) indices), equal normals shared."""
    v = vert.astype(np.float64)
    cross = np.cross(v[face[:, 1]] - v[face[:, 0]], v[face[:, 2]] - v[face[:, 0]])  # |cross| = 2 * area
    unit = cross / np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-20)
    corner_vertex = face.reshape(-1)
    corner_face = np.repeat(np.arange(len(face)), 3)
    # Pair every corner with every corner at the same vertex (groups are small).
    order = np.argsort(corner_vertex, kind="stable")
    counts = np.bincount(corner_vertex, minlength=len(vert))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    group_size = counts[corner_vertex[order]]
    left = np.repeat(order, group_size)
    within = np.arange(len(left)) - np.repeat(np.cumsum(group_size) - group_size, group_size)
    right = order[starts[corner_vertex[left]] + within]
    fl, fr = corner_face[left], corner_face[right]
    smooth = (unit[fl] * unit[fr]).sum(axis=1) >= np.cos(np.deg2rad(crease_deg))
    normal = np.zeros((len(corner_vertex), 3))
    np.add.at(normal, left[smooth], cross[fr[smooth]])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-20)
    normal = normal.astype(np.float32)
    _, first, index = np.unique(np.round(normal * 1e4).astype(np.int32), axis=0,
                                return_index=True, return_inverse=True)
    return normal[first], index.reshape(-1, 3).astype(np.int32)


def simplify_mesh(mesh: MeshData, target: int, textured: bool, weld_tol_m: float) -> SimplifiedMesh:
    """Decimate one triangle mesh to about `target` triangles (quadric edge collapse)."""
    if fast_simplification is None:
        raise ImportError("fast render needs the 'fast-simplification' package: pip install fast-simplification")
    points, uvs, tris = _weld_corners(mesh, textured, weld_tol_m)
    if target < len(tris):
        _, _, collapses = fast_simplification.simplify(
            points, tris, target_count=target, return_collapses=True, preserve_border=textured)
        new_points, new_tris, mapping = fast_simplification.replay_simplification(points, tris, collapses)
    else:
        new_points, new_tris, mapping = points, tris, np.arange(len(points))
    new_tris = np.asarray(new_tris, dtype=np.int32).reshape(-1, 3)
    new_uvs = np.zeros((0, 2))
    if textured:
        # Each new vertex takes the texture coordinate of the nearest original vertex that
        # collapsed into it (seams are borders, so all of those lie in one UV chart).
        members = np.flatnonzero(mapping >= 0)
        dist = np.linalg.norm(points[members] - new_points[mapping[members]], axis=1)
        order = np.lexsort((dist, mapping[members]))
        owners, first = np.unique(mapping[members][order], return_index=True)
        nearest = np.zeros(len(new_points), dtype=np.int64)
        nearest[owners] = members[order][first]
        new_uvs = uvs[nearest]
    normal, facenormal = crease_normals(new_points, new_tris)
    return SimplifiedMesh(new_points.astype(np.float32), new_uvs.astype(np.float32), new_tris, normal, facenormal)


def fits(mesh: SimplifiedMesh, source: MeshData) -> bool:
    """Whether the result fits in the source's slots of the compiled model (and is smaller)."""
    n = len(mesh.vert)
    texcoords_fit = len(mesh.texcoord) == 0 or n <= len(source.texcoord)
    return (len(mesh.face) < len(source.face) and n <= len(source.vert)
            and len(mesh.normal) <= len(source.normal) and texcoords_fit)


_FIELDS = ("vert", "texcoord", "face", "normal", "facenormal")


def cached_simplify(source: MeshData, cfg: SimplifyConfig, textured: bool,
                    cache_dir: Path | None) -> tuple[SimplifiedMesh, bool]:
    """simplify_mesh through an on-disk cache; returns (mesh, was_cached)."""
    target = target_faces(source, cfg)
    textured = textured and source.textured
    path = None
    if cache_dir is not None:
        h = hashlib.sha256(f"v{ALGORITHM_VERSION} {target} {textured} {cfg.weld_tol_m!r}".encode())
        h.update(source.digest())
        path = cache_dir / f"{h.hexdigest()[:32]}.npz"
        if path.exists():
            try:
                with np.load(path, allow_pickle=False) as z:
                    return SimplifiedMesh(*(z[k] for k in _FIELDS)), True
            except (OSError, ValueError, KeyError):
                pass  # unreadable entry: recompute and overwrite
    mesh = simplify_mesh(source, target, textured, cfg.weld_tol_m)
    if path is not None:
        try:
            buf = io.BytesIO()
            np.savez(buf, **{k: getattr(mesh, k) for k in _FIELDS})
            atomic_write_bytes(path, buf.getvalue())  # parallel workers never read half a file
        except OSError:
            pass  # a read-only cache only costs time
    return mesh, False


def meshes_on_subtree(model: mujoco.MjModel, body_id: int) -> set[int]:
    """Mesh ids of geoms on `body_id` or any body below it (rigidly carried along)."""
    inside = np.zeros(model.nbody, dtype=bool)
    inside[body_id] = True
    for b in range(body_id + 1, model.nbody):  # parents always come before children
        inside[b] = inside[model.body_parentid[b]]
    geoms = np.flatnonzero(inside[model.geom_bodyid] & (model.geom_type == mujoco.mjtGeom.mjGEOM_MESH))
    return {int(model.geom_dataid[g]) for g in geoms}


def visible_meshes(model: mujoco.MjModel, geom_groups: tuple[int, ...]) -> dict[int, tuple[int, bool]]:
    """mesh id -> (number of visible geoms drawing it, whether any draws it textured)."""
    uses: dict[int, tuple[int, bool]] = {}
    for g in range(model.ngeom):
        if (model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and int(model.geom_group[g]) in geom_groups
                and model.geom_rgba[g, 3] > 0):
            mesh_id, mat = int(model.geom_dataid[g]), int(model.geom_matid[g])
            textured = mat >= 0 and bool((model.mat_texid[mat] >= 0).any())
            count, was_textured = uses.get(mesh_id, (0, False))
            uses[mesh_id] = (count + 1, was_textured or textured)
    return uses


def write_mesh(render_model: mujoco.MjModel, source_model: mujoco.MjModel, mesh_id: int,
               mesh: SimplifiedMesh) -> None:
    """Overwrite mesh `mesh_id` of render_model in place (check `fits` first).

    The counts of vertices, normals and texture coordinates stay as they are: the unused
    tails of those blocks are simply never indexed."""
    n, nf = len(mesh.vert), len(mesh.face)
    va, fa = int(source_model.mesh_vertadr[mesh_id]), int(source_model.mesh_faceadr[mesh_id])
    na, ta = int(source_model.mesh_normaladr[mesh_id]), int(source_model.mesh_texcoordadr[mesh_id])
    render_model.mesh_vert[va:va + n] = mesh.vert
    render_model.mesh_normal[na:na + len(mesh.normal)] = mesh.normal
    render_model.mesh_face[fa:fa + nf] = mesh.face
    render_model.mesh_facenormal[fa:fa + nf] = mesh.facenormal
    if len(mesh.texcoord):
        render_model.mesh_texcoord[ta:ta + n] = mesh.texcoord
        render_model.mesh_facetexcoord[fa:fa + nf] = mesh.face
    render_model.mesh_facenum[mesh_id] = nf


def simplified_render_model(model: mujoco.MjModel, cfg: SimplifyConfig, geom_groups: tuple[int, ...],
                            cache_dir: Path | None, overrides: dict[int, SimplifyConfig] | None = None,
                            ) -> tuple[mujoco.MjModel, SimplifyStats]:
    """A copy of `model` whose visible meshes are simplified; `model` is untouched.

    overrides: mesh id -> settings for that mesh instead of `cfg` (e.g. finer meshes for
    the parts that ride along with a camera and are always seen from close by)."""
    import time

    start = time.perf_counter()
    render_model = model.__copy__()
    uses = visible_meshes(model, geom_groups)
    overrides = overrides or {}
    before = after = hits = kept = 0
    for mesh_id, (count, textured) in uses.items():
        source = MeshData.from_model(model, mesh_id)
        mesh, hit = cached_simplify(source, overrides.get(mesh_id, cfg), textured, cache_dir)
        hits += int(hit)
        before += len(source.face) * count
        if fits(mesh, source):
            write_mesh(render_model, model, mesh_id, mesh)
            after += len(mesh.face) * count
        else:
            kept += 1
            after += len(source.face) * count
    return render_model, SimplifyStats(len(uses), kept, before, after, hits, time.perf_counter() - start)
