"""CPML's three models in PyTorch Geometric, with the module names the Rust side loads.

Train here, export with `export.py`, run in CPML (`cpml infer`, the fusion server). The Rust
definitions are in `gnn/src/`; the state-dict names and shapes are listed in `docs/models.md`.
Graphs are complete (each node attends to / receives from every other node; the thesis's) or,
for GATv2 and ECC, neighbourhoods of the centroids (`knn_edge_index` and `radius_edge_index`,
the same rules as CPML's `edges = "knn:K"` and `"radius:R:K"`; `edge_index` takes the text),
optionally with the sources' offsets as edge attributes (`edge_offsets`).
GATv2 adds the self-loops itself; ECC uses its root weight for the node itself.
"""

import torch
import torch.nn.functional as F
from torch.nn import Dropout, Linear, ModuleList, ReLU, Sequential
from torch_geometric.nn import BatchNorm, GATv2Conv, NNConv


def complete_edge_index(n: int) -> torch.Tensor:
    """All ordered pairs (j → i), i ≠ j: the complete directed graph on n nodes."""
    src = torch.arange(n).repeat_interleave(n)
    dst = torch.arange(n).repeat(n)
    keep = src != dst
    return torch.stack([src[keep], dst[keep]])


CENTROID = slice(3, 6)
"""The node features that hold the voxel's centroid (metres, before any standardisation)."""


def _nearest_edge_index(pos: torch.Tensor, k: int, max_sq_dist=None) -> torch.Tensor:
    """Edges j → i from each node's k nearest other nodes by Euclidean distance of `pos`, ties
    to the lower index, keeping only those within `max_sq_dist` (float32) when given: the one
    rule behind CPML's kNN and radius neighbourhoods."""
    n = pos.shape[0]
    d = ((pos[:, None, :] - pos[None, :, :]) ** 2).sum(-1)
    d.fill_diagonal_(float("inf"))
    k = min(k, n - 1)
    # a stable sort keeps equal distances in index order
    nearest = torch.sort(d, dim=1, stable=True)
    keep = torch.ones(n, k, dtype=torch.bool) if max_sq_dist is None else nearest.values[:, :k] <= max_sq_dist
    dst = torch.arange(n)[:, None].expand(n, k)
    return torch.stack([nearest.indices[:, :k][keep], dst[keep]])


def knn_edge_index(pos: torch.Tensor, k: int) -> torch.Tensor:
    """Edges j → i from each node's k nearest other nodes by Euclidean distance of `pos`, ties
    to the lower index (CPML's rule; PyG's `knn_graph` breaks ties by its own search order).
    A graph of at most k + 1 nodes is complete."""
    return _nearest_edge_index(pos, k)


def radius_edge_index(pos: torch.Tensor, radius_mm: int, max_neighbours: int) -> torch.Tensor:
    """Edges j → i from the nodes within radius_mm / 1000 metres of i (boundary included), at
    most max_neighbours of them, nearest first with ties to the lower index (CPML's rule; PyG's
    `radius_graph(max_num_neighbors)` keeps an arbitrary subset)."""
    # the squared radius in float32, as CPML compares it
    r = torch.tensor(radius_mm, dtype=torch.float32) / torch.tensor(1000.0, dtype=torch.float32)
    return _nearest_edge_index(pos, max_neighbours, r * r)


def parse_edges(text: str):
    """CPML's `edges` text: `complete` → None, `knn:K` → ("knn", K), `radius:R[:K]` →
    ("radius", R in millimetres, K; 32 when not given). ValueError otherwise."""
    kind, _, rest = text.partition(":")
    if text == "complete":
        return None
    if kind == "knn" and rest.isdigit() and 1 <= int(rest) <= 256:
        return ("knn", int(rest))
    if kind == "radius":
        r, _, k = rest.partition(":")
        k = k or "32"
        try:
            r_mm = round(float(r) * 1000.0)
        except ValueError:
            r_mm = 0
        if 1 <= r_mm <= 50_000 and k.isdigit() and 1 <= int(k) <= 256:
            return ("radius", r_mm, int(k))
    raise ValueError(f"{text!r}: expected complete, knn:K or radius:R[:K]")


def edge_index(pos: torch.Tensor, edges) -> torch.Tensor:
    """The edges of a graph with centroids `pos` for `parse_edges`'s result."""
    if edges is None:
        return complete_edge_index(pos.shape[0])
    if edges[0] == "knn":
        return knn_edge_index(pos, edges[1])
    return radius_edge_index(pos, edges[1], edges[2])


def edge_offsets(pos: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
    """Each edge's attribute: the source's offset from the target, p_j − p_i."""
    src, dst = edge_index
    return pos[src] - pos[dst]


class Gatv2Net(torch.nn.Module):
    """Standard GATv2 (hidden 64, 4 heads, 3 layers) or Complex GATv2 (128, 8, 4, LayerNorm)."""

    def __init__(self, in_features, hidden, heads, layers, attention_dropout, layer_dropout, layer_norm,
                 head_hidden, head_dropout=0.5, residual=False, edge_offsets=False):
        super().__init__()
        self.layer_dropout = layer_dropout
        self.input_proj = Linear(in_features, hidden)
        self.convs = ModuleList([
            GATv2Conv(hidden, hidden // heads, heads=heads, concat=True, add_self_loops=True,
                      negative_slope=0.2, dropout=attention_dropout, residual=residual,
                      # self-loops get offset 0, as in CPML (PyG's default fills in the mean)
                      **({"edge_dim": 3, "fill_value": 0.0} if edge_offsets else {}))
            for _ in range(layers)
        ])
        self.norms = ModuleList([BatchNorm(hidden) for _ in range(layers)])
        self.layer_norm = torch.nn.LayerNorm(hidden, eps=1e-5) if layer_norm else None
        self.head = Sequential(Linear(hidden, head_hidden), ReLU(), Dropout(head_dropout), Linear(head_hidden, 1))

    def forward(self, x, edge_index, edge_attr=None):
        h = self.input_proj(x)
        for conv, norm in zip(self.convs, self.norms):
            h = F.elu(norm(conv(h, edge_index, edge_attr)))
            h = F.dropout(h, self.layer_dropout, self.training)
        if self.layer_norm is not None:
            h = self.layer_norm(h)
        return self.head(h).squeeze(-1)


class EccNet(torch.nn.Module):
    """ECC: NNConv(64, 64, aggr='mean') with edge network Linear(128→32) → ReLU → Linear(32→64·64)
    fed with [h_i ‖ h_j] (target ‖ source) of the layer's input, and with `edge_offsets` also
    the edge's offset p_j − p_i (Linear(131→32); pass the offsets as `edge_attr`)."""

    def __init__(self, in_features, hidden=64, layers=3, edge_hidden=32, layer_dropout=0.2, head_hidden=128,
                 edge_offsets=False):
        super().__init__()
        self.layer_dropout = layer_dropout
        self.input_proj = Linear(in_features, hidden)
        attribute = 2 * hidden + (3 if edge_offsets else 0)
        self.convs = ModuleList([
            NNConv(hidden, hidden,
                   Sequential(Linear(attribute, edge_hidden), ReLU(), Linear(edge_hidden, hidden * hidden)),
                   aggr="mean", root_weight=True, bias=True)
            for _ in range(layers)
        ])
        self.norms = ModuleList([BatchNorm(hidden) for _ in range(layers)])
        self.head = Sequential(Linear(hidden, head_hidden), ReLU(), Linear(head_hidden, 1))

    def forward(self, x, edge_index, edge_attr=None):
        h = self.input_proj(x)
        src, dst = edge_index
        offsets = [] if edge_attr is None else [edge_attr]
        for conv, norm in zip(self.convs, self.norms):
            attribute = torch.cat([h[dst], h[src]] + offsets, dim=-1)
            h = F.relu(norm(conv(h, edge_index, attribute)))
            h = F.dropout(h, self.layer_dropout, self.training)
        return self.head(h).squeeze(-1)


class VoxelMlp(torch.nn.Module):
    """The per-voxel baseline: Standard GATv2's input layer and head without the convolutions."""

    def __init__(self, in_features):
        super().__init__()
        self.input_proj = Linear(in_features, 64)
        self.head = Sequential(Linear(64, 128), ReLU(), Dropout(0.5), Linear(128, 1))

    def forward(self, x, edge_index, edge_attr=None):
        return self.head(F.relu(self.input_proj(x))).squeeze(-1)


def build(arch: str, window: int, residual: bool = False, edge_offsets: bool = False) -> torch.nn.Module:
    """The model for an architecture name and temporal window (T1: 16 features, T3/T5: 17).

    `residual` selects GATv2Conv(residual=True) (PyG ≥ 2.5), CPML's `--residual` variant;
    `edge_offsets` GATv2Conv(edge_dim=3, fill_value=0.0), or for ECC the offset appended to the
    edge network's input, CPML's `--edge-offsets` (feed it `edge_offsets(x[:, CENTROID],
    edge_index)` on kNN graphs).
    """
    features = 16 if window == 1 else 17
    gatv2 = ("standard-gatv2", "complex-gatv2")
    if residual and arch not in gatv2:
        raise ValueError(f"{arch}: only the GATv2 models have a residual variant")
    if edge_offsets and arch not in gatv2 + ("ecc",):
        raise ValueError(f"{arch}: only the GATv2 and ECC models take edge offsets")
    if arch == "standard-gatv2":
        return Gatv2Net(features, 64, 4, 3, 0.2, 0.0, False, 128, residual=residual, edge_offsets=edge_offsets)
    if arch == "complex-gatv2":
        return Gatv2Net(features, 128, 8, 4, 0.0, 0.3, True, 256, residual=residual, edge_offsets=edge_offsets)
    if arch == "ecc":
        return EccNet(features, edge_offsets=edge_offsets)
    if arch == "voxel-mlp":
        return VoxelMlp(features)
    raise ValueError(f"unknown architecture {arch!r}: standard-gatv2, complex-gatv2, ecc or voxel-mlp")
