"""Export a parity fixture from the PyTorch reference (shared/tools/torch-ref) for corrmoe's tests.

Builds a small CorrMoE with the reference, warms its BatchNorm running statistics with a few
training-mode forwards (PMix off), then evaluates it on a synthetic two-view batch and writes one
safetensors file holding
  * every parameter and running statistic, renamed and laid out as corrmoe's burn modules name them
    (channels-last linear weights [in, out]; the annular convolutions as linear maps over slots);
  * the input `input.xs` [B,N,4], `input.ys` [B,N] and the reference outputs `output.*`.
It also prints the model's configuration as TOML for the test to build the same network.

Usage (CPU is enough; needs torch and numpy):
  python3 tools/parity/export_fixture.py --ref ../shared/tools/torch-ref \
      --out crates/corrmoe-model/tests/fixtures/parity.safetensors
"""
import argparse
import math
import sys

import json
import struct

import numpy as np
import torch

try:
    from safetensors.torch import save_file
except ImportError:  # the format is small enough to write by hand
    def save_file(tensors, path, metadata=None):
        header, blobs, offset = {"__metadata__": metadata or {}}, [], 0
        for name in sorted(tensors):
            t = tensors[name].detach().to(torch.float32).contiguous().cpu()
            blob = t.numpy().tobytes()
            header[name] = {"dtype": "F32", "shape": list(t.shape),
                            "data_offsets": [offset, offset + len(blob)]}
            blobs.append(blob)
            offset += len(blob)
        text = json.dumps(header).encode()
        text += b" " * (-len(text) % 8)
        with open(path, "wb") as f:
            f.write(struct.pack("<Q", len(text)) + text + b"".join(blobs))

CFG = dict(C=16, L=2, E=3, top_k=1, heads=4, k1=9, k2=6, M=8, n_oa=2, stem_resblocks=1,
           gate="paper", moe_impl="dense")
B, N = 2, 96


def two_view_batch(rng):
    xs, ys = [], []
    for _ in range(B):
        ang = rng.uniform(0.1, 0.4)
        axis = rng.normal(size=3); axis /= np.linalg.norm(axis)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        R = np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K
        t = rng.normal(size=3); t /= np.linalg.norm(t)
        X = np.c_[rng.uniform(-1, 1, (N, 2)) * 2, rng.uniform(3, 8, N)]
        X2 = X @ R.T + t
        p1 = X[:, :2] / X[:, 2:]
        p2 = X2[:, :2] / X2[:, 2:] + rng.normal(scale=1e-3, size=(N, 2))
        out = rng.random(N) < 0.5
        p2[out] = rng.uniform(-0.6, 0.6, (out.sum(), 2))
        E = K_t(t) @ R
        h1 = np.c_[p1, np.ones(N)]; h2 = np.c_[p2, np.ones(N)]
        Ex1 = h1 @ E.T; Etx2 = h2 @ E
        num = (h2 * Ex1).sum(1) ** 2
        d = num * (1 / (Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + 1e-15) + 1 / (Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2 + 1e-15))
        xs.append(np.c_[p1, p2]); ys.append(d)
    return (torch.tensor(np.array(xs), dtype=torch.float32).unsqueeze(1),
            torch.tensor(np.array(ys), dtype=torch.float32))


def K_t(t):
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def linear_from_conv(w):            # Conv2d 1x1 weight [out, in, 1, 1] -> [in, out]
    return w[:, :, 0, 0].t().contiguous()


def slots_from_conv(w):             # Conv2d (1, s) weight [out, in, 1, s] -> [s*in, out], slot-major
    return w[:, :, 0, :].permute(2, 1, 0).reshape(-1, w.shape[0]).contiguous()


def export(model):
    out = {}

    def lin(prefix, m, conv=True):
        out[f"{prefix}.weight"] = linear_from_conv(m.weight) if conv else m.weight.t().contiguous()
        out[f"{prefix}.bias"] = m.bias

    def bn(prefix, m):
        out[f"{prefix}.gamma"], out[f"{prefix}.beta"] = m.weight, m.bias
        out[f"{prefix}.running_mean"], out[f"{prefix}.running_var"] = m.running_mean, m.running_var

    def resblock(prefix, m):
        lin(f"{prefix}.fc1", m.left[0]); bn(f"{prefix}.bn1", m.left[2])
        lin(f"{prefix}.fc2", m.left[4]); bn(f"{prefix}.bn2", m.left[6])
        if m.right is not None:
            lin(f"{prefix}.shortcut", m.right)

    def preact(prefix, seq):        # IN, BN, act, conv
        bn(f"{prefix}.bn", seq[1]); lin(f"{prefix}.fc", seq[3])

    def gate(prefix, seq):          # conv, BN, GELU, conv, BN
        lin(f"{prefix}.fc1", seq[0]); bn(f"{prefix}.bn1", seq[1])
        lin(f"{prefix}.fc2", seq[3]); bn(f"{prefix}.bn2", seq[4])

    def pcn(prefix, seq):           # IN, BN, act, conv, IN, BN, act, conv
        bn(f"{prefix}.bn1", seq[1]); lin(f"{prefix}.fc1", seq[3])
        bn(f"{prefix}.bn2", seq[5]); lin(f"{prefix}.fc2", seq[7])

    for s, st in (("stage1", model.stage1), ("stage2", model.stage2)):
        lin(f"{s}.stem", st.stem[0]); bn(f"{s}.stem_bn", st.stem[1])
        for i, blk in enumerate(st.stem[3:]):
            resblock(f"{s}.stem_blocks.{i}", blk)
        preact(f"{s}.implicit.pool.assign", st.pool.conv)
        for i, f in enumerate(st.oa):
            preact(f"{s}.implicit.filters.{i}.conv1", f.conv1)
            bn(f"{s}.implicit.filters.{i}.bn_m", f.conv2[0]); lin(f"{s}.implicit.filters.{i}.conv_m", f.conv2[2])
            preact(f"{s}.implicit.filters.{i}.conv3", f.conv3)
        preact(f"{s}.implicit.unpool.assign", st.unpool.conv)
        lin(f"{s}.mdab.embed", st.mdab.embed[0]); bn(f"{s}.mdab.embed_bn", st.mdab.embed[2])
        gate(f"{s}.mdab.spatial", st.mdab.sa)
        pcn(f"{s}.mdab.pcn1", st.mdab.pcn1); gate(f"{s}.mdab.neighbour", st.mdab.na)
        pcn(f"{s}.mdab.pcn2", st.mdab.pcn2); gate(f"{s}.mdab.channel", st.mdab.ca)
        for name, seq in (("ring", st.annular.conv1), ("merge", st.annular.conv2)):
            out[f"{s}.annular.{name}.weight"] = slots_from_conv(seq[0].weight)
            out[f"{s}.annular.{name}.bias"] = seq[0].bias
            bn(f"{s}.annular.{name}_bn", seq[1])
        if st.reduce is not None:
            resblock(f"{s}.reduce", st.reduce)
        lin(f"{s}.linear0", st.linear0)
        for l, layer in enumerate(st.fusion):
            p = f"{s}.fusion.{l}"
            for n in "qkvo":
                lin(f"{p}.attn.{n}", getattr(layer.attn, n), conv=False)
            for n in ("norm1", "norm2"):
                ln = getattr(layer, n)
                out[f"{p}.{n}.gamma"], out[f"{p}.{n}.beta"] = ln.weight, ln.bias
            lin(f"{p}.moe.router1", layer.moe.router[0], conv=False)
            lin(f"{p}.moe.router2", layer.moe.router[2], conv=False)
            for e, ex in enumerate(layer.moe.experts):
                lin(f"{p}.moe.experts.{e}.fc1", ex.fc1, conv=False)
                lin(f"{p}.moe.experts.{e}.fc2", ex.fc2, conv=False)
        resblock(f"{s}.pred", st.pred)
        lin(f"{s}.linear1", st.linear1)
        if st.predict:
            resblock(f"{s}.head.block", st.head[0]); lin(f"{s}.head.out", st.head[1])
    return {k: v.detach().float().contiguous() for k, v in out.items()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ref", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    sys.path.insert(0, args.ref)
    import corrmoe_ref as ref

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    cfg = ref.CorrMoEConfig(**CFG)
    model = ref.CorrMoE(cfg)
    model.p_mix = 0.0
    model.train()
    with torch.no_grad():
        for _ in range(3):
            xs, ys = two_view_batch(rng)
            model(xs, ys)
    model.eval()
    xs, ys = two_view_batch(rng)
    with torch.no_grad():
        o = model(xs, ys)
    tensors = export(model)
    n_params = sum(p.numel() for p in model.parameters())
    tensors["input.xs"] = xs[:, 0].contiguous()
    tensors["input.ys"] = ys.contiguous()
    for i, lg in enumerate(o["logits"]):
        tensors[f"output.logits.{i}"] = lg.float().contiguous()
    tensors["output.e_hat"] = o["e_hat"].float().contiguous()
    tensors["output.y_hat"] = o["y_hat"].float().contiguous()
    tensors["output.kept1"] = o["idx1"].float().contiguous()
    tensors["output.kept2"] = o["idx2"].float().contiguous()
    save_file(tensors, args.out, metadata={"params": str(n_params), "torch": torch.__version__})
    print(f"wrote {args.out}: {len(tensors)} tensors, {n_params} parameters")


if __name__ == "__main__":
    main()
