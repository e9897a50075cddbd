// Assembles the transformer's input tokens for every chain of every episode (SPEC section 5):
//   out [episodes * chains, Nq + Nc, 24]:
//     query token k < Nq:   [x_t of (episode, chain, k) (10 slots), query[episode, k, 10..24]]
//     context token j:      context[episode, j, 0..24]
// each slot multiplied by the model's token mask (bit s of `slot_mask`, for ablations such as
// coordinate-only tokens). x_t [episodes, chains, Nq, 10]; query [episodes, Nq, 24];
// context [episodes, Nc, 24].

struct Params {
    episodes: u32,
    chains: u32,
    queries: u32,
    contexts: u32,
    slot_mask: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x_t: array<f32>;
@group(0) @binding(2) var<storage, read> query: array<f32>;
@group(0) @binding(3) var<storage, read> context: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

const TOKEN: u32 = 24u;
const STATE: u32 = 10u;

@compute @workgroup_size(256)
fn assemble(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = (wid.x + wid.y * nwg.x) * 256u + lid.x;
    let n = p.queries + p.contexts;
    if (i >= p.episodes * p.chains * n * TOKEN) {
        return;
    }
    let slot = i % TOKEN;
    let k = (i / TOKEN) % n;
    let scene = i / (TOKEN * n);          // episode * chains + chain
    let e = scene / p.chains;
    var v = 0.0;
    if (k < p.queries) {
        if (slot < STATE) {
            v = x_t[(scene * p.queries + k) * STATE + slot];
        } else {
            v = query[(e * p.queries + k) * TOKEN + slot];
        }
    } else {
        v = context[(e * p.contexts + k - p.queries) * TOKEN + slot];
    }
    out[i] = select(0.0, v, ((p.slot_mask >> slot) & 1u) != 0u);
}
