"""The GDN network (Appendix D): an EdgeConv PointNet++ backbone and a shared-MLP C2F head.

    EdgeConvs([32, 64], k=20) -> Subsample(1024) -> EdgeConvs([128, 128, 256], k=10)
    -> Subsample(256) -> EdgeConvs([512, 512, 1024], k=10) -> Subsample(64)
    -> shared MLP (1x1 conv) -> (64, Ny, Nz, 8)

Uniform subsampling is a prefix: the input cloud comes in a uniformly random order (the data
pipeline and the Detector shuffle it with a seed), so its first n points are a uniform sample, and
every level's points are a prefix of the level above. The grasp points are the first M inputs,
which lets targets be assigned before the forward pass.

An EdgeConv layer at level points i with neighbours j (k nearest in xyz, taken from the level
above for the first layer of a block, PointNet++ style, then within the level) computes
max_j W_i f_i + W_j f_j + W_p (p_j - p_i), then batch norm and LeakyReLU. This is the DGCNN edge
function h(f_i, f_j - f_i) reparameterised, so the per-point products are computed once per point
and only gathered per edge (k times cheaper than an MLP per edge); norm and activation are applied
after the max, which is the same thing for a positive norm scale and again k times cheaper.
The neighbour graph is in xyz (static), not in feature space: cheaper, and the paper's point
levels are spatial. On CPU it is found with scipy's k-d tree, elsewhere by dense distances; a
graph contained in one already searched is taken from it (PrefixNeighbours: 3 searches, not 6).
`extractor="pointnet"` drops the W_i f_i term: a PointNet++ set abstraction (shared MLP over
neighbours' features and relative positions, max-pooled), the backbone ablation.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from .c2f_encoding import CHANNELS


@dataclass(frozen=True)
class NetConfig:
    name: str = "paper"
    num_points: int = 2048  # input size; the Detector resamples every cloud to it
    widths: tuple = ((32, 64), (128, 128, 256), (512, 512, 1024))  # EdgeConv widths per block
    ks: tuple = (20, 10, 10)  # neighbours per block
    subsample: tuple = (1024, 256, 64)  # points after each block; the last is M, the grasp points
    head: tuple = (512, 256)  # hidden widths of the shared MLP
    grid: tuple = (24, 25)  # Ny x Nz coarse orientations
    extractor: str = "edgeconv"  # or "pointnet" (ablation)
    c2f: bool = True  # False: one regressed pose per grasp point (a 1 x 1 grid), the S4G-like ablation
    cos_roll: bool = True  # False: roll regressed directly (ablation)
    extra: dict = field(default_factory=dict)  # free-form notes carried into config.json

    def __post_init__(self):
        if len(self.widths) != 3 or len(self.ks) != 3 or len(self.subsample) != 3:
            raise ValueError("widths, ks and subsample need one entry per block (3)")
        if self.extractor not in ("edgeconv", "pointnet"):
            raise ValueError(f"extractor must be 'edgeconv' or 'pointnet', not {self.extractor!r}")
        levels = (self.num_points, *self.subsample)
        if any(a < b for a, b in zip(levels, levels[1:])):
            raise ValueError(f"point levels must not grow: {levels}")

    @property
    def out_grid(self) -> tuple[int, int]:
        return tuple(self.grid) if self.c2f else (1, 1)

    @property
    def num_grasp_points(self) -> int:
        return self.subsample[-1]

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> NetConfig:
        d = dict(d)
        for key in ("widths",):
            if key in d:
                d[key] = tuple(tuple(w) for w in d[key])
        for key in ("ks", "subsample", "head", "grid"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)


CONFIGS = {
    "paper": NetConfig(),
    # CPU default: a quarter of the paper's widths in the two deep blocks (about 1/10 of its
    # multiply-adds), same levels, k and grid; sized so ~45 min of 2 CPU threads sees many epochs.
    "default": NetConfig(name="default", widths=((32, 64), (64, 64, 128), (128, 128, 256)), head=(256, 256)),
    # Tests only.
    "tiny": NetConfig(
        name="tiny",
        num_points=256,
        widths=((8, 16), (16, 16, 32), (32, 32, 64)),
        ks=(8, 8, 8),
        subsample=(128, 64, 16),
        head=(32,),
        grid=(6, 5),
    ),
}


def named_config(name: str, **overrides) -> NetConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown network config {name!r}; known: {sorted(CONFIGS)}")
    return replace(CONFIGS[name], **overrides)


def knn(query: torch.Tensor, source: torch.Tensor, k: int, distances: bool = False):
    """(B, Q, 3), (B, S, 3) -> (B, Q, k) indices of the k nearest source points (no grad). With
    `distances`: (indices, their distances, nearest first), distances None where the search
    does not sort them (the dense one)."""
    k = min(k, source.shape[1])
    if query.device.type == "cpu":
        return knn_kdtree(query, source, k, distances)
    index = knn_dense(query, source, k)
    return (index, None) if distances else index


def knn_kdtree(query: torch.Tensor, source: torch.Tensor, k: int, distances: bool = False):
    # On CPU a k-d tree visits O(k log S) points per query; the dense distances and their top-k
    # touch all S of them and were half of the forward pass.
    q = query.detach().float().numpy()
    s = source.detach().float().numpy()
    workers = torch.get_num_threads()
    found = [cKDTree(s_b).query(q_b, k=k, workers=workers) for q_b, s_b in zip(q, s)]
    index = torch.from_numpy(np.stack([i.reshape(len(q_b), k) for (_, i), q_b in zip(found, q)]).astype(np.int64))
    if not distances:
        return index
    return index, np.stack([d.reshape(len(q_b), k) for (d, _), q_b in zip(found, q)])


def knn_dense(query: torch.Tensor, source: torch.Tensor, k: int) -> torch.Tensor:
    with torch.no_grad(), torch.autocast(query.device.type, enabled=False):
        q, s = query.float(), source.float()
        # |q|² is constant along a row, so |s|² - 2 q·s ranks the neighbours: one fused op.
        d = torch.baddbmm((s * s).sum(-1)[:, None, :], q, s.transpose(1, 2), alpha=-2.0)
        return d.topk(k, dim=-1, largest=False, sorted=False).indices


class PrefixNeighbours:
    """The k nearest neighbours of the first q points among the first s points of one cloud (B, N, 3),
    each search run once per forward pass.

    Every level is a prefix of the cloud, so most graphs the network asks for are contained in one
    it already has: each query point is searched on its own, so the neighbours of the first q points
    are the first q rows of a graph over q' >= q queries (same s, k); and the k nearest are the
    first k of a nearest-first search for k' > k wherever the k-th and (k+1)-th distances differ
    (the set is then unique). A row with a tie there is searched again on its own, which is what
    a search of all the rows gives it.
    """

    def __init__(self, points: torch.Tensor):
        self.points = points
        self.found: dict[int, list] = {}  # source size -> [(queries, k, index, distances or None)]

    def __call__(self, q: int, s: int, k: int) -> torch.Tensor:
        k = min(k, s)
        for q_had, k_had, index, dist in self.found.get(s, ()):
            if q_had < q:
                continue
            if k_had == k:
                return index[:, :q]
            if k_had > k and dist is not None:
                return self._narrowed(index[:, :q, :k], dist[:, :q, k - 1] == dist[:, :q, k], s)
        index, dist = knn(self.points[:, :q], self.points[:, :s], k, distances=True)
        self.found.setdefault(s, []).append((q, k, index, dist))
        return index

    def _narrowed(self, index: torch.Tensor, tied: np.ndarray, s: int) -> torch.Tensor:
        """The first k of a wider graph (B, Q, k), with the rows `tied` (B, Q) searched again."""
        if not tied.any():
            return index
        index = index.clone()
        for b in np.flatnonzero(tied.any(1)):
            rows = torch.from_numpy(np.flatnonzero(tied[b]))
            index[b, rows] = knn(self.points[b : b + 1, rows], self.points[b : b + 1, :s], index.shape[2])[0]
        return index


def gather(features: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """(B, S, C) features, (B, Q, k) indices -> (B, Q, k, C)."""
    b, s, c = features.shape
    flat = index if b == 1 else index + torch.arange(b, device=index.device).view(b, 1, 1) * s
    # index_select of rows: what advanced indexing gives, about 4x faster on CPU.
    return features.reshape(b * s, c).index_select(0, flat.reshape(-1)).view(*index.shape, c)


def max_over_neighbours(features: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """max_j features[j] over each (B, Q, k) neighbourhood -> (B, Q, C).

    The arg-max is found without autograd and the winners are gathered per channel, so the
    backward pass scatters B·Q·C gradients instead of B·Q·k·C (the max routes them to one j).
    """
    if not (torch.is_grad_enabled() and features.requires_grad):
        return gather(features, index).amax(dim=2)  # inference: no winners to remember
    with torch.no_grad():
        arg = gather(features, index).max(dim=2).indices  # (B, Q, C) position within k
        winner = index.gather(2, arg)  # (B, Q, C) source index per channel
    return features.gather(1, winner)


class EdgeConv(nn.Module):
    def __init__(self, c_in: int, c_out: int, edge: bool = True):
        super().__init__()
        self.neighbour = nn.Linear(c_in, c_out, bias=False)
        self.centre = nn.Linear(c_in, c_out, bias=True) if edge else None
        self.offset = nn.Linear(3, c_out, bias=not edge)
        self.norm = nn.BatchNorm1d(c_out)
        self.act = nn.LeakyReLU(0.2)

    def forward(self, f_src, p_src, p_dst, index, f_dst=None):
        """f_src (B, S, C), p_src (B, S, 3), p_dst (B, Q, 3), index (B, Q, k) -> (B, Q, C_out).

        W_p (p_j - p_i) splits into W_p p_j, maxed with the neighbour term, and -W_p p_i, which is
        constant over j and so added after the max: no per-edge arithmetic is left but the max.
        """
        out = max_over_neighbours(self.neighbour(f_src) + self.offset(p_src), index) - self.offset(p_dst)
        if self.centre is not None:
            out = out + self.centre(f_dst)
        b, q, c = out.shape
        return self.act(self.norm(out.reshape(b * q, c)).reshape(b, q, c))


class GDN(nn.Module):
    def __init__(self, config: NetConfig):
        super().__init__()
        self.config = config
        edge = config.extractor == "edgeconv"
        blocks, c_in = [], 3
        for widths in config.widths:
            layers = nn.ModuleList()
            for w in widths:
                layers.append(EdgeConv(c_in, w, edge))
                c_in = w
            blocks.append(layers)
        self.blocks = nn.ModuleList(blocks)
        ny, nz = config.out_grid
        mlp, c = [], 2 * c_in  # local feature of the grasp point + global max over its level
        for w in config.head:
            mlp += [nn.Linear(c, w), nn.LayerNorm(w), nn.LeakyReLU(0.2)]
            c = w
        self.head = nn.Sequential(*mlp)
        self.out = nn.Linear(c, ny * nz * CHANNELS)
        with torch.no_grad():
            # Focal-loss prior: start every cell at confidence 0.01 so the many negatives do not
            # swamp the first steps.
            bias = self.out.bias.view(ny * nz, CHANNELS)
            bias.zero_()
            bias[:, 0] = -float(np.log(99.0))
            if config.cos_roll:
                bias[:, 6] = 1.0  # roll 0 until learned, keeps atan2 away from its singularity

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) centred, gravity-aligned, uniformly shuffled cloud -> (B, M, Ny, Nz, 8)."""
        cfg = self.config
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
        if points.shape[1] < cfg.subsample[0]:
            raise ValueError(f"need at least {cfg.subsample[0]} points, got {points.shape[1]}")
        n_prev = points.shape[1]
        feats = points
        neighbours = PrefixNeighbours(points)
        levels = (n_prev, *cfg.subsample[:-1])
        for block, k, n in zip(self.blocks, cfg.ks, levels):
            p_src, p_dst = points[:, :n_prev], points[:, :n]
            feats = block[0](feats, p_src, p_dst, neighbours(n, n_prev, k), feats[:, :n])
            if len(block) > 1:
                index = neighbours(n, n, k)  # the first block runs within its own level: the same graph
                for layer in block[1:]:
                    feats = layer(feats, p_dst, p_dst, index, feats)
            n_prev = n
        m = cfg.subsample[-1]
        # Subsample(M): each grasp point pools the features of its neighbours in the last level.
        local = max_over_neighbours(feats, neighbours(m, n_prev, cfg.ks[-1]))
        glob = feats.max(dim=1, keepdim=True).values.expand(-1, m, -1)
        out = self.out(self.head(torch.cat([local, glob], dim=-1)))
        ny, nz = cfg.out_grid
        return out.view(points.shape[0], m, ny, nz, CHANNELS)


def count_macs(config: NetConfig) -> int:
    """Multiply-adds one forward pass performs: its linear layers (elementwise ops, the max and the
    k-d tree neighbour search left out). The reparameterised EdgeConv applies its weights per point,
    not per edge, so k does not appear."""
    levels = (config.num_points, *config.subsample[:-1])  # where each block runs
    edge = config.extractor == "edgeconv"
    macs, c_in = 0, 3
    for b, widths in enumerate(config.widths):
        n, n_src = levels[b], levels[max(b - 1, 0)]
        for li, w in enumerate(widths):
            src = n_src if li == 0 else n
            macs += src * c_in * w + (n * c_in * w if edge else 0) + (src + n) * 3 * w  # neighbour, centre, offsets
            c_in = w
    m = config.subsample[-1]
    c = 2 * c_in
    for w in config.head:
        macs += m * c * w
        c = w
    return macs + m * c * config.out_grid[0] * config.out_grid[1] * CHANNELS
