// Element-wise maps over flat f32 arrays: GELU (exact erf) and the residual add.
//   out[i] = gelu(a[i])      (op 0; b is bound but unread)
//   out[i] = a[i] + b[i]     (op 1)

struct Params {
    len: u32,
    op: u32,
}

const OP_GELU: u32 = 0u;
const OP_ADD: u32 = 1u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(256)
fn map(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = (wid.x + wid.y * nwg.x) * 256u + lid.x;
    if (i >= p.len) {
        return;
    }
    if (p.op == OP_GELU) {
        out[i] = gelu(a[i]);
    } else {
        out[i] = a[i] + b[i];
    }
}
