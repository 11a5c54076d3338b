"""Export a PyG model's weights for CPML, with a test graph and the logits PyG computes for it.

    pip install torch torch_geometric safetensors
    python examples/pyg/export.py --arch standard-gatv2 --window 3 --out model.safetensors \
        [--residual] [--edges knn:16|radius:0.5 [--edge-offsets]] [--state trained.pt] \
        [--graph graph.json --logits expected.json] [--input-norm norm.json] [--threshold 0.3]

Then `cpml infer --arch standard-gatv2 --window 3 [--residual] [--edges knn:16 [--edge-offsets]]
--model model.safetensors --graph graph.json` prints the same logits (within 1e-4). Without `--state` the weights are the random
initialisation (after one training-mode pass, so BatchNorm's running statistics are not the
defaults), which is enough to check the loading.

Optional extras CPML reads from the same file: `input_norm.mean` / `input_norm.std` ([F], the
per-feature standardisation applied before the network; give `--input-norm` a JSON file
`{"mean": [...], "std": [...]}` if you trained on standardised features) and
`decision.threshold` ([1], the probability above which a voxel is called occupied).
"""

import argparse
import json

import torch
from safetensors.torch import save_file

from cpml_models import CENTROID, build, edge_index, edge_offsets, parse_edges


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--arch", required=True, choices=["standard-gatv2", "complex-gatv2", "ecc", "voxel-mlp"])
    p.add_argument("--residual", action="store_true", help="GATv2Conv(residual=True)")
    p.add_argument("--edges", type=parse_edges, default=None, metavar="complete|knn:K|radius:R[:K]",
                   help="graph edges: complete (default), each node's K nearest by centroid, or the nodes within R metres (at most K, nearest first; GATv2, ECC)")
    p.add_argument("--edge-offsets", action="store_true",
                   help="the sources' offsets as edge attributes (GATv2Conv(edge_dim=3, fill_value=0.0); ECC: appended to the edge network's input; needs --edges knn:K or radius:R)")
    p.add_argument("--input-norm", help='JSON {"mean": [...], "std": [...]} to store with the weights')
    p.add_argument("--threshold", type=float, help="decision threshold on the probability to store")
    p.add_argument("--window", type=int, default=3, choices=[1, 3, 5])
    p.add_argument("--out", required=True)
    p.add_argument("--state", help="a torch state dict (.pt) to export instead of fresh weights")
    p.add_argument("--graph", default="graph.json")
    p.add_argument("--logits", default="expected.json")
    p.add_argument("--nodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=1)
    a = p.parse_args()

    if a.edge_offsets and a.edges is None:
        p.error("--edge-offsets needs --edges knn:K or radius:R")
    torch.manual_seed(a.seed)
    model = build(a.arch, a.window, a.residual, a.edge_offsets)
    features = 16 if a.window == 1 else 17
    x = torch.rand(a.nodes, features)
    x[:, CENTROID] *= 5.0  # centroids a few metres apart, as in a hall
    pos = x[:, CENTROID]
    edges = edge_index(pos, a.edges)
    edge_attr = edge_offsets(pos, edges) if a.edge_offsets else None
    extra = {}
    if a.input_norm:
        with open(a.input_norm) as f:
            norm = json.load(f)
        extra["input_norm.mean"] = torch.tensor(norm["mean"], dtype=torch.float32)
        extra["input_norm.std"] = torch.tensor(norm["std"], dtype=torch.float32)
    if a.threshold is not None:
        extra["decision.threshold"] = torch.tensor([a.threshold], dtype=torch.float32)
    if a.state:
        model.load_state_dict(torch.load(a.state))
    else:
        model.train()
        model(x, edges, edge_attr)  # moves the running statistics
    model.eval()
    with torch.no_grad():
        inputs = x
        if "input_norm.mean" in extra:
            inputs = (x - extra["input_norm.mean"]) / extra["input_norm.std"]
        # the neighbourhoods and offsets come from the raw centroids, as in CPML
        logits = model(inputs, edges, edge_attr)
    # safetensors wants contiguous tensors; num_batches_tracked (int64) is kept, CPML ignores it
    tensors = {k: v.contiguous() for k, v in model.state_dict().items()}
    tensors.update(extra)
    save_file(tensors, a.out)
    with open(a.graph, "w") as f:
        json.dump({"x": x.tolist()}, f)
    with open(a.logits, "w") as f:
        json.dump({"logits": logits.tolist()}, f)
    print(f"wrote {a.out} ({sum(p.numel() for p in model.parameters())} parameters), {a.graph}, {a.logits}")


if __name__ == "__main__":
    main()
