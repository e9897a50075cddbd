// The pointer decoder (SPEC section 6): per query token i of every scene,
//   s_ij = q_i . k_j / sqrt(d) over the real context tokens j, stay score s_i0,
//   p_i  = softmax [s_i1 .. s_iNc, s_i0],
//   x0_hat_i = sum_j p_ij a_j + p_i0 a_i + r dec_i    (a = anchor state, token slots 10..20;
//   r = p.residual, the host's POINTER_RESIDUAL)
// and the output in the objective's form, out = alpha x_t + beta x_T + gamma x0_hat.
//   qs  [scenes * Nq, d + 1]: pointer.query(h_i) with pointer.stay(h_i) as its last column
//   kp  [scenes * Nc, d]:     pointer.key(h_j)
//   dec [scenes * Nq, 10]:    the MLP decoder
//   x_t [scenes * Nq, 10]
//   anchors [episodes, Nq + Nc, 24]: slots 0..10 of query tokens hold x_T, slots 10..20 anchors;
//     with p.biased, followed by the pointer bias [episodes, Nq, Nc + 1] added to s_ij (the
//     last column to the stay score)
//   mask [scenes, Nq + Nc] u32
//   out [scenes * Nq, 10], p [scenes * Nq, Nc + 1] (last column: stay). Padded queries: zeros.

struct Params {
    scenes: u32,
    chains: u32,
    queries: u32,
    contexts: u32,
    d: u32,
    scale: f32,
    alpha: f32,
    beta: f32,
    gamma: f32,
    residual: f32,
    biased: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> qs: array<f32>;
@group(0) @binding(2) var<storage, read> kp: array<f32>;
@group(0) @binding(3) var<storage, read> dec: array<f32>;
@group(0) @binding(4) var<storage, read> x_t: array<f32>;
@group(0) @binding(5) var<storage, read> anchors: array<f32>;
@group(0) @binding(6) var<storage, read> mask: array<u32>;
@group(0) @binding(7) var<storage, read_write> out: array<f32>;
@group(0) @binding(8) var<storage, read_write> prob: array<f32>;

const TOKEN: u32 = 24u;
const STATE: u32 = 10u;

// The pointer bias of query row `row`'s column j (0 without one).
fn bias(row: u32, j: u32) -> f32 {
    if (p.biased == 0u) {
        return 0.0;
    }
    let n = p.queries + p.contexts;
    let e = row / p.queries / p.chains;
    let start = p.scenes / p.chains * n * TOKEN;
    return anchors[start + ((e * p.queries + row % p.queries) * (p.contexts + 1u) + j)];
}

fn score(row: u32, j: u32) -> f32 {
    let q = row * (p.d + 1u);
    let k = (row / p.queries * p.contexts + j) * p.d;
    var s = 0.0;
    for (var c = 0u; c < p.d; c++) {
        s = fma(qs[q + c], kp[k + c], s);
    }
    if (p.biased != 0u) {
        return fma(s, p.scale, bias(row, j));
    }
    return s * p.scale;
}

@compute @workgroup_size(64)
fn pointer(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let row = (wid.x + wid.y * nwg.x) * 64u + lid.x;    // scene * Nq + i
    if (row >= p.scenes * p.queries) {
        return;
    }
    let s = row / p.queries;
    let i = row % p.queries;
    let n = p.queries + p.contexts;
    let e = s / p.chains;
    let width = p.contexts + 1u;
    if (mask[s * n + i] == 0u) {
        for (var c = 0u; c < STATE; c++) {
            out[row * STATE + c] = 0.0;
        }
        for (var j = 0u; j < width; j++) {
            prob[row * width + j] = 0.0;
        }
        return;
    }
    let stay = qs[row * (p.d + 1u) + p.d] + bias(row, p.contexts);
    var m = stay;
    for (var j = 0u; j < p.contexts; j++) {
        if (mask[s * n + p.queries + j] != 0u) {
            m = max(m, score(row, j));
        }
    }
    var total = exp(stay - m);
    for (var j = 0u; j < p.contexts; j++) {
        var pj = 0.0;
        if (mask[s * n + p.queries + j] != 0u) {
            pj = exp(score(row, j) - m);
        }
        prob[row * width + j] = pj;
        total += pj;
    }
    let inv = 1.0 / total;
    let p_stay = exp(stay - m) * inv;
    prob[row * width + p.contexts] = p_stay;
    var x0: array<f32, 10>;
    let own = (e * n + i) * TOKEN;
    for (var c = 0u; c < STATE; c++) {
        x0[c] = p_stay * anchors[own + 10u + c] + p.residual * dec[row * STATE + c];
    }
    for (var j = 0u; j < p.contexts; j++) {
        let pj = prob[row * width + j] * inv;
        prob[row * width + j] = pj;
        let a = (e * n + p.queries + j) * TOKEN + 10u;
        for (var c = 0u; c < STATE; c++) {
            x0[c] = fma(pj, anchors[a + c], x0[c]);
        }
    }
    for (var c = 0u; c < STATE; c++) {
        out[row * STATE + c] = p.alpha * x_t[row * STATE + c] + p.beta * anchors[own + c]
            + p.gamma * x0[c];
    }
}
