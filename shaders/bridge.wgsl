// The reverse step of the Brownian bridge over every chain at once (SPEC section 7):
//   x_n = c_x0 x0_hat + c_xT x_T + c_xt x_t + c_z z,   z ~ N(0, 1) from the counter of the
// element, with the coefficients of the step t -> n computed on the host in f64 (see
// src/bridge/step.rs). The last step (t = 0) is c_x0 = 1, others 0: the state becomes x0_hat.
//   x_t, x0_hat, out [episodes, chains, tokens, 10]; x_T [episodes, tokens, 10];
//   mask [episodes, tokens] u32 (1 = real query token). Padded tokens keep x_t.
// Noise counter: (token * 10 + dim, step index, (first_episode + e) * chains + c, 0).

struct Params {
    episodes: u32,
    chains: u32,
    tokens: u32,
    step_index: u32,
    first_episode: u32,
    key_lo: u32,
    key_hi: u32,
    _pad: u32,
    c_x0: f32,
    c_xT: f32,
    c_xt: f32,
    c_z: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x_t: array<f32>;
@group(0) @binding(2) var<storage, read> x0_hat: array<f32>;
@group(0) @binding(3) var<storage, read> x_T: array<f32>;
@group(0) @binding(4) var<storage, read> mask: array<u32>;
@group(0) @binding(5) var<storage, read_write> out: array<f32>;

const STATE: u32 = 10u;

@compute @workgroup_size(256)
fn reverse_step(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = (wid.x + wid.y * nwg.x) * 256u + lid.x;
    let per_chain = p.tokens * STATE;
    if (i >= p.episodes * p.chains * per_chain) {
        return;
    }
    let within = i % per_chain;            // token * 10 + dim
    let chain = (i / per_chain) % p.chains;
    let e = i / (per_chain * p.chains);
    let token = within / STATE;
    if (mask[e * p.tokens + token] == 0u) {
        out[i] = x_t[i];
        return;
    }
    var v = p.c_x0 * x0_hat[i] + p.c_xT * x_T[e * per_chain + within] + p.c_xt * x_t[i];
    if (p.c_z != 0.0) {
        let counter = vec4<u32>(within, p.step_index, (p.first_episode + e) * p.chains + chain, 0u);
        v += p.c_z * normal(counter, vec2<u32>(p.key_lo, p.key_hi));
    }
    out[i] = v;
}
