"""Run a CPML model file in PyTorch Geometric: its weights in the modules of `cpml_models.py`,
its graph construction and input standardisation from the file's own metadata.

    pip install torch torch_geometric safetensors
    python examples/pyg/run_cpml_model.py --model models/fleet.safetensors --graph graph.json

prints `{"logits": [...]}` for the graph (`{"x": [[...], ...]}`, the format of `cpml infer
--graph`), which `cpml infer --model models/fleet.safetensors --graph graph.json` should match
within 1e-4. `--nodes N --write-graph graph.json` first writes a random graph of N nodes with
centroids spread over a 12 m hall, so the two can be compared on any machine with torch.
"""

import argparse
import json

import torch
from safetensors import safe_open

from cpml_models import CENTROID, build, edge_index, edge_offsets, parse_edges


def load(path: str):
    """The PyG module for a CPML file, its edges (`parse_edges`), whether it takes edge
    offsets, and its input standardisation (mean, std) or None."""
    with safe_open(path, "pt") as f:
        meta = (f.metadata() or {}).get("cpml.model")
        if meta is None:
            raise SystemExit(f"{path}: no cpml.model metadata (a PyG file: give it to cpml, not here)")
        spec = json.loads(meta)
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    edges = parse_edges(spec.get("edges", "complete"))
    offsets = bool(spec.get("edge_offsets", False))
    model = build(spec["arch"], spec["window"], spec.get("residual", False), offsets)
    norm = None
    if "input_norm.mean" in tensors:
        norm = (tensors.pop("input_norm.mean"), tensors.pop("input_norm.std"))
    tensors.pop("decision.threshold", None)
    # CPML does not store BatchNorm's step counter; every other name must match exactly
    missing, unexpected = model.load_state_dict(tensors, strict=False)
    missing = [m for m in missing if not m.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise SystemExit(f"{path}: names do not match the PyG module: missing {missing}, unexpected {unexpected}")
    return model.eval(), edges, offsets, norm


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--model", required=True)
    p.add_argument("--graph", required=True)
    p.add_argument("--nodes", type=int, help="first write a random graph of this many nodes to --graph")
    p.add_argument("--seed", type=int, default=1)
    a = p.parse_args()
    model, edges, offsets, norm = load(a.model)
    if a.nodes:
        torch.manual_seed(a.seed)
        features = model.input_proj.in_features
        x = torch.randn(a.nodes, features)
        x[:, 3:5] = torch.rand(a.nodes, 2) * 12.0 - 6.0
        x[:, 5] = torch.rand(a.nodes) * 2.0
        with open(a.graph, "w") as f:
            json.dump({"x": x.tolist()}, f)
    with open(a.graph) as f:
        x = torch.tensor(json.load(f)["x"], dtype=torch.float32)
    pos = x[:, CENTROID]
    graph = edge_index(pos, edges)
    edge_attr = edge_offsets(pos, graph) if offsets else None
    inputs = x if norm is None else (x - norm[0]) / norm[1]
    with torch.no_grad():
        logits = model(inputs, graph, edge_attr)
    print(json.dumps({"logits": logits.tolist()}))


if __name__ == "__main__":
    main()
