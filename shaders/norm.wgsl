// LayerNorm over the last dimension: y = (x - mean) / sqrt(var + eps) * gamma + beta.
//   x, y [rows, d]; gamma, beta [d]. One workgroup per row, two passes (mean, then the centred
//   sum of squares) so a large mean does not cancel the variance. The mean itself is summed as
//   x - x[0] (shifted data), so rows with a large common offset keep their digits.

struct Params {
    rows: u32,
    d: u32,
    eps: f32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> gamma: array<f32>;
@group(0) @binding(3) var<storage, read> beta: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

const THREADS: u32 = 128u;
var<workgroup> partial: array<f32, 128>;

// Sum of `v` over the workgroup; every thread gets the result.
fn workgroup_sum(lid: u32, v: f32) -> f32 {
    partial[lid] = v;
    workgroupBarrier();
    for (var stride = THREADS / 2u; stride > 0u; stride /= 2u) {
        if (lid < stride) {
            partial[lid] += partial[lid + stride];
        }
        workgroupBarrier();
    }
    let total = partial[0];
    workgroupBarrier();
    return total;
}

@compute @workgroup_size(128)
fn layer_norm(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.d;
    let shift = x[base];
    var s = 0.0;
    for (var c = lid.x; c < p.d; c += THREADS) {
        s += x[base + c] - shift;
    }
    let mean = shift + workgroup_sum(lid.x, s) / f32(p.d);
    var q = 0.0;
    for (var c = lid.x; c < p.d; c += THREADS) {
        let v = x[base + c] - mean;
        q += v * v;
    }
    let inv = 1.0 / sqrt(workgroup_sum(lid.x, q) / f32(p.d) + p.eps);
    for (var c = lid.x; c < p.d; c += THREADS) {
        y[base + c] = (x[base + c] - mean) * inv * gamma[c] + beta[c];
    }
}
