// Batched EM for full-covariance 3D Gaussian mixtures (SPEC section 4), many scenes at once.
//   Points are sorted by scene and centred per scene by the host; scene s owns points
//   offsets[s] .. offsets[s + 1] and components s * K .. s * K + state[s].k.
//   A component is 5 vec4: (weight, mean), (precision factor P = L^-1: p00, p10, p11, p20),
//   (p21, p22, log_norm, empty), (covariance c00, c10, c11, c20), (c21, c22, 0, 0), where
//   Sigma = L L^T and log_norm = ln weight - ln det L - 1.5 ln(2 pi).
//   One iteration: estep (per point), loglik (workgroup per scene), mstep (workgroup per
//   component). A scene's phase: 0 running, 1 stopping (converged or out of iterations: this
//   iteration's M-step still applies, as in scikit-learn), 2 done.

struct Params {
    scenes: u32,
    k: u32,           // K, components per scene (padded)
    points: u32,
    final_pass: u32,  // 1: E-step and log-likelihood of every scene with its final parameters
    reg_covar: f32,
    tol: f32,
    max_iter: u32,
    _pad: u32,
}

struct Scene {
    phase: u32,
    iterations: u32,
    converged: u32,
    k: u32,
    ll: f32,
    prev: f32,
    final_ll: f32,
    _pad: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> points: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> scene_of: array<u32>;
@group(0) @binding(3) var<storage, read> offsets: array<u32>;
@group(0) @binding(4) var<storage, read_write> comps: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> resp: array<f32>;
@group(0) @binding(6) var<storage, read_write> point_ll: array<f32>;
@group(0) @binding(7) var<storage, read_write> state: array<Scene>;

const LOG_2PI: f32 = 1.8378770664093453;
// Responsibility mass below which a component is empty (scikit-learn adds 10 eps to it).
const EMPTY_MASS: f32 = 1e-3;

var<workgroup> acc_a: array<vec4<f32>, 256>;
var<workgroup> acc_b: array<vec4<f32>, 256>;

fn group_id(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

fn log_density(c: u32, x: vec3<f32>) -> f32 {
    let m = comps[c * 5u];
    let q0 = comps[c * 5u + 1u];
    let q1 = comps[c * 5u + 2u];
    let d = x - m.yzw;
    let y0 = q0.x * d.x;
    let y1 = q0.y * d.x + q0.z * d.y;
    let y2 = q0.w * d.x + q1.x * d.y + q1.y * d.z;
    return q1.z - 0.5 * (y0 * y0 + y1 * y1 + y2 * y2);
}

@compute @workgroup_size(256)
fn estep(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = group_id(wid, nwg) * 256u + lid;
    if (i >= p.points) {
        return;
    }
    let s = scene_of[i];
    if (p.final_pass == 0u && state[s].phase != 0u) {
        return;
    }
    let x = points[i].xyz;
    let ks = state[s].k;
    var best = -3.0e38;
    for (var k = 0u; k < ks; k++) {
        let c = s * p.k + k;
        if (comps[c * 5u].x > 0.0) {
            best = max(best, log_density(c, x));
        }
    }
    var sum = 0.0;
    for (var k = 0u; k < ks; k++) {
        let c = s * p.k + k;
        if (comps[c * 5u].x > 0.0) {
            sum += exp(log_density(c, x) - best);
        }
    }
    let lse = best + log(sum);
    for (var k = 0u; k < p.k; k++) {
        let c = s * p.k + k;
        var r = 0.0;
        if (k < ks && comps[c * 5u].x > 0.0) {
            r = exp(log_density(c, x) - lse);
        }
        resp[i * p.k + k] = r;
    }
    point_ll[i] = lse;
}

@compute @workgroup_size(256)
fn loglik(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let s = group_id(wid, nwg);
    if (s >= p.scenes) {
        return;
    }
    let phase = state[s].phase;
    if (p.final_pass == 0u && phase != 0u) {
        if (lid == 0u && phase == 1u) {
            state[s].phase = 2u;
        }
        return;
    }
    let lo = offsets[s];
    let hi = offsets[s + 1u];
    var sum = 0.0;
    for (var i = lo + lid; i < hi; i += 256u) {
        sum += point_ll[i];
    }
    acc_a[lid] = vec4<f32>(sum, 0.0, 0.0, 0.0);
    workgroupBarrier();
    for (var w = 128u; w > 0u; w >>= 1u) {
        if (lid < w) {
            acc_a[lid] += acc_a[lid + w];
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        let mean = acc_a[0].x / f32(max(hi - lo, 1u));
        if (p.final_pass != 0u) {
            state[s].final_ll = mean;
            return;
        }
        let it = state[s].iterations + 1u;
        state[s].iterations = it;
        state[s].prev = state[s].ll;
        state[s].ll = mean;
        if (it > 1u && abs(mean - state[s].prev) < p.tol) {
            state[s].converged = 1u;
            state[s].phase = 1u;
        } else if (it >= p.max_iter) {
            state[s].phase = 1u;
        }
    }
}

@compute @workgroup_size(256)
fn mstep(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let g = group_id(wid, nwg);
    let s = g / p.k;
    let k = g % p.k;
    // Uniform per workgroup: the barriers below are reached by all or none.
    if (s >= p.scenes || k >= state[s].k || state[s].phase == 2u) {
        return;
    }
    let c = s * p.k + k;
    let lo = offsets[s];
    let hi = offsets[s + 1u];
    var a = vec4<f32>(0.0);
    for (var i = lo + lid; i < hi; i += 256u) {
        let r = resp[i * p.k + k];
        a += r * vec4<f32>(1.0, points[i].xyz);
    }
    acc_a[lid] = a;
    workgroupBarrier();
    for (var w = 128u; w > 0u; w >>= 1u) {
        if (lid < w) {
            acc_a[lid] += acc_a[lid + w];
        }
        workgroupBarrier();
    }
    let mass = acc_a[0].x;
    let empty = mass < EMPTY_MASS || comps[c * 5u + 2u].w != 0.0;
    var mean = comps[c * 5u].yzw;
    if (!empty) {
        mean = acc_a[0].yzw / mass;
    }
    // Second pass: the centred covariance.
    var d0 = vec4<f32>(0.0);
    var d1 = vec4<f32>(0.0);
    if (!empty) {
        for (var i = lo + lid; i < hi; i += 256u) {
            let r = resp[i * p.k + k];
            let d = points[i].xyz - mean;
            d0 += r * vec4<f32>(d.x * d.x, d.y * d.x, d.y * d.y, d.z * d.x);
            d1 += r * vec4<f32>(d.z * d.y, d.z * d.z, 0.0, 0.0);
        }
    }
    workgroupBarrier();
    acc_a[lid] = d0;
    acc_b[lid] = d1;
    workgroupBarrier();
    for (var w = 128u; w > 0u; w >>= 1u) {
        if (lid < w) {
            acc_a[lid] += acc_a[lid + w];
            acc_b[lid] += acc_b[lid + w];
        }
        workgroupBarrier();
    }
    if (lid != 0u) {
        return;
    }
    let reg = p.reg_covar;
    var cov0 = vec4<f32>(reg, 0.0, reg, 0.0);
    var cov1 = vec4<f32>(0.0, reg, 0.0, 0.0);
    var weight = 0.0;
    if (!empty) {
        cov0 = acc_a[0] / mass + vec4<f32>(reg, 0.0, reg, 0.0);
        cov1 = acc_b[0] / mass + vec4<f32>(0.0, reg, 0.0, 0.0);
        weight = mass / f32(max(hi - lo, 1u));
    }
    // Cholesky of [[c00, c10, c20], [c10, c11, c21], [c20, c21, c22]]; a pivot that rounding
    // drives to zero or below is held at sqrt(reg_covar).
    let floor_pivot = sqrt(reg);
    let l00 = sqrt(max(cov0.x, reg));
    let l10 = cov0.y / l00;
    let l20 = cov0.w / l00;
    let l11 = max(sqrt(max(cov0.z - l10 * l10, 0.0)), floor_pivot);
    let l21 = (cov1.x - l20 * l10) / l11;
    let l22 = max(sqrt(max(cov1.y - l20 * l20 - l21 * l21, 0.0)), floor_pivot);
    let p00 = 1.0 / l00;
    let p11 = 1.0 / l11;
    let p22 = 1.0 / l22;
    let p10 = -l10 * p00 / l11;
    let p21 = -l21 * p11 / l22;
    let p20 = -(l20 * p00 + l21 * p10) / l22;
    var log_norm = -3.0e38;
    if (weight > 0.0) {
        log_norm = log(weight) - log(l00) - log(l11) - log(l22) - 1.5 * LOG_2PI;
    }
    var flag = 0.0;
    if (empty) {
        flag = 1.0;
    }
    comps[c * 5u] = vec4<f32>(weight, mean);
    comps[c * 5u + 1u] = vec4<f32>(p00, p10, p11, p20);
    comps[c * 5u + 2u] = vec4<f32>(p21, p22, log_norm, flag);
    comps[c * 5u + 3u] = cov0;
    comps[c * 5u + 4u] = cov1;
}
