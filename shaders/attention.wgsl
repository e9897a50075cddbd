// Multi-head self-attention core with a key-padding mask, PyTorch's MultiheadAttention layout.
//   qkv [batch, tokens, 3d]: q | k | v along the last axis, head h owning columns h*dh..(h+1)*dh
//   of each (dh = d / heads); mask [batch, tokens] u32 (1 = real token);
//   out [batch, tokens, d] = softmax(q k^T / sqrt(dh) + B, padded keys excluded) v, per head.
//   With p.biased, bias [episodes, heads, tokens, tokens] is the additive B: scene b of the
//   chunk reads episode (p.first + b) / p.chains of the bound ones (an episode's chains share
//   it; p.first is the chunk's first scene's place among its first episode's chains, p.skip the
//   elements bound before that episode's bias).
// Padded queries and queries with no real key get zeros (PyTorch leaves them undefined).
//
// One invocation per (batch, head, query). Pass 1 finds the row maximum and the softmax
// denominator online; pass 2 accumulates p v in blocks of 64 dims, recomputing the scores, so
// any dh works with a fixed private accumulator. Scene token counts are small (tens), so the
// cost is dominated by the surrounding linear layers, not by this kernel.

struct Params {
    batch: u32,
    tokens: u32,
    d: u32,
    heads: u32,
    scale: f32,
    biased: u32,
    chains: u32,
    first: u32,
    skip: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<f32>;
@group(0) @binding(2) var<storage, read> mask: array<u32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

const BLOCK: u32 = 64u;

// The logit of the query at q_base and the key at k_base; b_row: the start of the query's
// bias row (read when p.biased), j the key's token.
fn score(q_base: u32, k_base: u32, dh: u32, b_row: u32, j: u32) -> f32 {
    var s = 0.0;
    for (var c = 0u; c < dh; c++) {
        s = fma(qkv[q_base + c], qkv[k_base + c], s);
    }
    if (p.biased != 0u) {
        return fma(s, p.scale, bias[b_row + j]);
    }
    return s * p.scale;
}

@compute @workgroup_size(64)
fn attention(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let id = (wid.x + wid.y * nwg.x) * 64u + lid.x;
    let n = p.tokens;
    if (id >= p.batch * p.heads * n) {
        return;
    }
    let i = id % n;
    let h = (id / n) % p.heads;
    let b = id / (n * p.heads);
    let dh = p.d / p.heads;
    let stride = 3u * p.d;
    let q_base = (b * n + i) * stride + h * dh;
    let out_base = (b * n + i) * p.d + h * dh;
    let b_row = p.skip + ((((p.first + b) / p.chains) * p.heads + h) * n + i) * n;

    // Pass 1: running maximum m and denominator l over the real keys.
    var m = -3.0e38;
    var l = 0.0;
    if (mask[b * n + i] != 0u) {
        for (var j = 0u; j < n; j++) {
            if (mask[b * n + j] == 0u) {
                continue;
            }
            let s = score(q_base, (b * n + j) * stride + p.d + h * dh, dh, b_row, j);
            if (s > m) {
                l = l * exp(m - s) + 1.0;
                m = s;
            } else {
                l += exp(s - m);
            }
        }
    }
    let inv_l = select(0.0, 1.0 / l, l > 0.0);

    // Pass 2: out = sum_j p_j v_j, 64 dims at a time.
    for (var c0 = 0u; c0 < dh; c0 += BLOCK) {
        let width = min(BLOCK, dh - c0);
        var acc: array<f32, 64>;
        if (inv_l > 0.0) {
            for (var j = 0u; j < n; j++) {
                if (mask[b * n + j] == 0u) {
                    continue;
                }
                let row = (b * n + j) * stride;
                let pj = exp(score(q_base, row + p.d + h * dh, dh, b_row, j) - m) * inv_l;
                let v_base = row + 2u * p.d + h * dh + c0;
                for (var c = 0u; c < width; c++) {
                    acc[c] = fma(pj, qkv[v_base + c], acc[c]);
                }
            }
        }
        for (var c = 0u; c < width; c++) {
            out[out_base + c0 + c] = acc[c];
        }
    }
}
