"""A plain-PyTorch twin of NemoSplat-rs's geometry estimator (crates/model/src/streamvggt/).

Written from our crate's definitions (and `shared/fixtures/streamvggt/README.md`, which they
follow), not from StreamVGGT's code: the DINOv2 tokenizer with registers, the alternating
frame / global aggregator with qk-norm and 2D RoPE, the camera head with its adaLN modulation
and 4 refinement iterations, the DPT depth head. Weights are read by their checkpoint keys from
a dict (`W`), so a missing key fails naming it. It uses PyTorch's own fused kernels
(`F.scaled_dot_product_attention`, `F.layer_norm`, `F.gelu`, `F.interpolate`): this is what a
PyTorch user would run, and what `scripts/bench_vs_pytorch.sh` times ours against.

Two modes, as in the crate: `forward_batch` (all frames, block-causal mask) and `stream_step`
(one frame against key/value caches of post-norm, post-RoPE keys; the camera head keeps one cache
per refinement iteration, `CameraStream::PerIteration`).
"""

import math

import torch
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Weights(dict):
    def __missing__(self, key):
        raise KeyError(f"weight `{key}` is missing from the checkpoint")


def ln(x, W, pre, eps):
    return F.layer_norm(x, (x.shape[-1],), W[pre + ".weight"], W[pre + ".bias"], eps)


def lin(x, W, pre):
    return F.linear(x, W[pre + ".weight"], W[pre + ".bias"])


def mlp(x, W, pre):
    return lin(F.gelu(lin(x, W, pre + ".fc1")), W, pre + ".fc2")


class Rope:
    """2D RoPE tables `[N, hd]` (first half of the head rotated by y, second by x, NeoX halves)."""

    def __init__(self, positions, head_dim, base):
        d = head_dim // 2
        k = torch.arange(d // 2, dtype=torch.float32)
        inv = 1.0 / torch.tensor(base, dtype=torch.float32).pow(2 * k / d)
        pos = torch.tensor(positions, dtype=torch.float32)  # [N, 2] (y, x)
        parts_c, parts_s = [], []
        for axis in range(2):
            a = pos[:, axis : axis + 1] * inv[None, :]
            a = torch.cat([a, a], dim=-1)
            parts_c.append(a.cos())
            parts_s.append(a.sin())
        self.cos = torch.cat(parts_c, dim=-1)
        self.sin = torch.cat(parts_s, dim=-1)
        self.d = d

    def repeat(self, times):
        r = Rope.__new__(Rope)
        r.cos, r.sin, r.d = self.cos.repeat(times, 1), self.sin.repeat(times, 1), self.d
        return r

    def apply(self, x):
        d, h = self.d, self.d // 2
        halves = []
        for off in (0, d):
            a, b = x[..., off : off + h], x[..., off + h : off + d]
            halves.append(torch.cat([-b, a], dim=-1))
        return x * self.cos + torch.cat(halves, dim=-1) * self.sin


def positions(specials, h, w):
    return [(0.0, 0.0)] * specials + [(float(r + 1), float(c + 1)) for r in range(h) for c in range(w)]


def qkv(x, W, pre, heads, qk_norm, rope):
    b, n, c = x.shape
    hd = c // heads
    t = lin(x, W, pre + ".qkv").reshape(b, n, 3, heads, hd).permute(2, 0, 3, 1, 4)
    q, k, v = t[0], t[1], t[2]
    if qk_norm:
        q = ln(q, W, pre + ".q_norm", 1e-5)
        k = ln(k, W, pre + ".k_norm", 1e-5)
    if rope is not None:
        q, k = rope.apply(q), rope.apply(k)
    return q, k, v


def attend(q, k, v, W, pre, mask):
    b, h, n, hd = q.shape
    o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    return lin(o.transpose(1, 2).reshape(b, n, h * hd), W, pre + ".proj")


def block(x, W, pre, heads, qk_norm, eps, rope=None, mask=None, cache=None):
    """Pre-norm block with LayerScale; with `cache` (a list of (k, v)) the tokens attend to the
    cached keys and their own, and their keys are appended."""
    q, k, v = qkv(ln(x, W, pre + ".norm1", eps), W, pre + ".attn", heads, qk_norm, rope)
    if cache is not None:
        kk = torch.cat([e[0] for e in cache] + [k], dim=2)
        vv = torch.cat([e[1] for e in cache] + [v], dim=2)
        cache.append((k, v))
        k, v = kk, vv
    x = x + attend(q, k, v, W, pre + ".attn", mask) * W[pre + ".ls1.gamma"]
    return x + mlp(ln(x, W, pre + ".norm2", eps), W, pre + ".mlp") * W[pre + ".ls2.gamma"]


def block_causal_mask(frames, n, dtype):
    f = torch.arange(frames * n) // n
    m = torch.zeros(frames * n, frames * n, dtype=dtype)
    return m.masked_fill(f[None, :] > f[:, None], torch.finfo(dtype).min)


class GeometryTwin:
    def __init__(self, W, cfg):
        self.W = Weights(W)
        self.cfg = cfg
        self.p = cfg["patch_size"]
        self.R = cfg["num_register_tokens"]
        self.specials = 1 + self.R

    # --- tokenizer (DINOv2 with registers) ---
    def pos_embed_for(self, h, w):
        pe = self.W["aggregator.patch_embed.pos_embed"]
        g = self.cfg["img_size"] // self.p
        if h == g and w == g:
            return pe
        c = pe.shape[2]
        grid = pe[:, 1:].reshape(1, g, g, c).permute(0, 3, 1, 2)
        r = F.interpolate(grid.float(), size=(h, w), mode="bicubic", antialias=True).to(pe.dtype)
        return torch.cat([pe[:, :1], r.permute(0, 2, 3, 1).reshape(1, h * w, c)], dim=1)

    def tokenize(self, images):
        W, pre = self.W, "aggregator.patch_embed"
        mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=images.dtype).view(1, 3, 1, 1)
        x = (images - mean) / std
        n, _, hh, ww = x.shape
        h, w = hh // self.p, ww // self.p
        t = F.conv2d(x, W[pre + ".patch_embed.proj.weight"], W[pre + ".patch_embed.proj.bias"], stride=self.p)
        t = t.flatten(2).transpose(1, 2)
        c = t.shape[2]
        t = torch.cat([W[pre + ".cls_token"].expand(n, 1, c), t], dim=1) + self.pos_embed_for(h, w)
        regs = W[pre + ".register_tokens"].expand(n, -1, c)
        t = torch.cat([t[:, :1], regs, t[:, 1:]], dim=1)
        tk = self.cfg["tokenizer"]
        for i in range(tk["depth"]):
            t = block(t, W, f"{pre}.blocks.{i}", tk["num_heads"], False, 1e-6)
        t = ln(t, W, pre + ".norm", 1e-6)
        return t[:, 1 + tk["num_register_tokens"] :]

    # --- aggregator ---
    def special_tokens(self, slot):
        cam = self.W["aggregator.camera_token"][:, slot]
        reg = self.W["aggregator.register_token"][:, slot]
        return torch.cat([cam, reg], dim=1)

    def input_tokens(self, images, first_slot):
        n = images.shape[0]
        patches = self.tokenize(images)
        c = patches.shape[2]
        rows = [torch.cat([self.special_tokens(first_slot), patches[:1]], dim=1)]
        if n > 1:
            rest = self.special_tokens(1).expand(n - 1, -1, c)
            rows.append(torch.cat([rest, patches[1:]], dim=1))
        return torch.cat(rows, dim=0)

    def rope(self, h, w):
        c = self.cfg["embed_dim"]
        return Rope(positions(self.specials, h, w), c // self.cfg["num_heads"], self.cfg["rope_freq"])

    def aggregate_batch(self, images):
        b, s, ch, hh, ww = images.shape
        flat = images.reshape(b * s, ch, hh, ww)
        h, w = hh // self.p, ww // self.p
        x = torch.cat([self.input_tokens(flat[bi * s : (bi + 1) * s], 0) for bi in range(b)], dim=0)
        _, n, c = x.shape
        rope = self.rope(h, w)
        rope_g = rope.repeat(s)
        mask = block_causal_mask(s, n, x.dtype)
        heads, out = self.cfg["num_heads"], []
        for i in range(self.cfg["depth"]):
            x = block(x, self.W, f"aggregator.frame_blocks.{i}", heads, True, 1e-5, rope)
            frame_out = x.reshape(b, s, n, c)
            g = block(x.reshape(b, s * n, c), self.W, f"aggregator.global_blocks.{i}", heads, True, 1e-5, rope_g, mask)
            out.append(torch.cat([frame_out, g.reshape(b, s, n, c)], dim=3))
            x = g.reshape(b * s, n, c)
        return out

    # --- camera head ---
    def pose_tokens(self, last):
        return ln(last[:, :, 0], self.W, "camera_head.token_norm", 1e-5)

    def modulated(self, t, raw):
        W, pre = self.W, "camera_head"
        b, s, d = t.shape
        inp = W[pre + ".empty_pose_tokens"].expand(b, s, 9) if raw is None else raw
        m = lin(F.silu(lin(inp, W, pre + ".embed_pose")), W, pre + ".poseLN_modulation.1")
        shift, scale, gate = m.chunk(3, dim=-1)
        normed = F.layer_norm(t, (d,), eps=1e-6)
        return gate * (normed * (1 + scale) + shift) + t

    def update(self, x, raw):
        delta = mlp(ln(x, self.W, "camera_head.trunk_norm", 1e-5), self.W, "camera_head.pose_branch")
        return delta if raw is None else raw + delta

    @staticmethod
    def activate(raw):
        return torch.cat([raw[..., :7], F.relu(raw[..., 7:9])], dim=-1)

    def camera(self, t, caches=None):
        cam = self.cfg["camera"]
        mask = None if caches is not None else block_causal_mask(t.shape[1], 1, t.dtype)
        raw, out = None, []
        for it in range(cam["iterations"]):
            x = self.modulated(t, raw)
            for d in range(cam["trunk_depth"]):
                cache = None if caches is None else caches[it][d]
                x = block(x, self.W, f"camera_head.trunk.{d}", cam["num_heads"], False, 1e-5, None, mask, cache)
            raw = self.update(x, raw)
            out.append(self.activate(raw))
        return out

    # --- DPT head ---
    @staticmethod
    def uv_embed(c, h, w, aspect, dtype):
        diag = math.sqrt(aspect * aspect + 1.0)
        sx, sy = aspect / diag, 1.0 / diag
        u = torch.linspace(-sx * (w - 1) / w, sx * (w - 1) / w, w, dtype=torch.float32)
        v = torch.linspace(-sy * (h - 1) / h, sy * (h - 1) / h, h, dtype=torch.float32)
        q = c // 4
        omega = (1.0 / 100.0 ** (torch.arange(q, dtype=torch.float64) / q)).float()
        uu = u[None, None, :] * omega[:, None, None]  # [q, 1, w]
        vv = v[None, :, None] * omega[:, None, None]  # [q, h, 1]
        parts = [uu.sin().expand(q, h, w), uu.cos().expand(q, h, w), vv.sin().expand(q, h, w), vv.cos().expand(q, h, w)]
        return (torch.cat(parts, dim=0) * 0.1).to(dtype)

    def conv(self, x, pre, stride=1, padding=0, bias=True):
        return F.conv2d(x, self.W[pre + ".weight"], self.W[pre + ".bias"] if bias else None, stride=stride, padding=padding)

    def rcu(self, x, pre):
        r = F.relu(x)
        return self.conv(F.relu(self.conv(r, pre + ".conv1", padding=1)), pre + ".conv2", padding=1) + r

    def fusion(self, x0, x1, pre, size):
        o = x0
        if x1 is not None:
            o = o + self.rcu(x1, pre + ".resConfUnit1")
        o = self.rcu(o, pre + ".resConfUnit2")
        if size is None:
            size = (2 * o.shape[2], 2 * o.shape[3])
        if tuple(o.shape[2:]) != tuple(size):
            o = F.interpolate(o, size=size, mode="bilinear", align_corners=True)
        return self.conv(o, pre + ".out_conv")

    def depth(self, tokens, img_h, img_w):
        W, pre, dp = self.W, "depth_head", self.cfg["dpt"]
        h, w = img_h // self.p, img_w // self.p
        aspect = img_w / img_h
        b, s = tokens[0].shape[:2]
        feats = []
        for i, l in enumerate(dp["layer_idx"]):
            t = tokens[l]
            n, d = t.shape[2], t.shape[3]
            x = t[:, :, self.specials :].reshape(b * s, n - self.specials, d)
            x = ln(x, W, pre + ".norm", 1e-5).transpose(1, 2).reshape(b * s, d, h, w)
            x = self.conv(x, f"{pre}.projects.{i}")
            x = x + self.uv_embed(x.shape[1], h, w, aspect, x.dtype)[None]
            rl = f"{pre}.resize_layers.{i}"
            if i == 0:
                x = F.conv_transpose2d(x, W[rl + ".weight"], W[rl + ".bias"], stride=4)
            elif i == 1:
                x = F.conv_transpose2d(x, W[rl + ".weight"], W[rl + ".bias"], stride=2)
            elif i == 3:
                x = self.conv(x, rl, stride=2, padding=1)
            feats.append(x)
        sc = pre + ".scratch"
        rn = [self.conv(f, f"{sc}.layer{i + 1}_rn", padding=1, bias=False) for i, f in enumerate(feats)]
        o = self.fusion(rn[3], None, sc + ".refinenet4", rn[2].shape[2:])
        o = self.fusion(o, rn[2], sc + ".refinenet3", rn[1].shape[2:])
        o = self.fusion(o, rn[1], sc + ".refinenet2", rn[0].shape[2:])
        o = self.fusion(o, rn[0], sc + ".refinenet1", None)
        o = self.conv(o, sc + ".output_conv1", padding=1)
        hh, ww = h * self.p, w * self.p
        if tuple(o.shape[2:]) != (hh, ww):
            o = F.interpolate(o, size=(hh, ww), mode="bilinear", align_corners=True)
        o = o + self.uv_embed(o.shape[1], hh, ww, aspect, o.dtype)[None]
        o = self.conv(F.relu(self.conv(o, sc + ".output_conv2.0", padding=1)), sc + ".output_conv2.2")
        depth = o[:, 0:1].exp().permute(0, 2, 3, 1).reshape(b, s, hh, ww, 1)
        conf = (o[:, 1:2].exp() + 1.0).reshape(b, s, hh, ww)
        return depth, conf

    # --- the estimator ---
    def forward_batch(self, images):
        """`images: [B, S, 3, H, W]` in [0, 1] -> (pose iterations, depth, depth_conf)."""
        tokens = self.aggregate_batch(images)
        poses = self.camera(self.pose_tokens(tokens[-1]))
        depth, conf = self.depth(tokens, images.shape[3], images.shape[4])
        return poses, depth, conf

    def stream(self):
        cam = self.cfg["camera"]
        return {
            "agg": [[] for _ in range(self.cfg["depth"])],
            "cam": [[[] for _ in range(cam["trunk_depth"])] for _ in range(cam["iterations"])],
            "seen": 0,
        }

    def stream_step(self, image, st):
        """`image: [1, 3, H, W]` -> its outputs, appending it to the caches in `st`."""
        _, _, hh, ww = image.shape
        h, w = hh // self.p, ww // self.p
        x = self.input_tokens(image, 0 if st["seen"] == 0 else 1)
        _, n, c = x.shape
        rope = self.rope(h, w)
        heads, tokens = self.cfg["num_heads"], []
        for i in range(self.cfg["depth"]):
            x = block(x, self.W, f"aggregator.frame_blocks.{i}", heads, True, 1e-5, rope)
            g = block(x, self.W, f"aggregator.global_blocks.{i}", heads, True, 1e-5, rope, None, st["agg"][i])
            tokens.append(torch.cat([x.reshape(1, 1, n, c), g.reshape(1, 1, n, c)], dim=3))
            x = g
        st["seen"] += 1
        poses = self.camera(self.pose_tokens(tokens[-1]), st["cam"])
        depth, conf = self.depth(tokens, hh, ww)
        return poses, depth, conf
