// Element-wise maps over flat f32 arrays: GELU (exact erf), the residual add, and the add of
// one row of a table repeated over a batch (type and step embeddings).
//   out[i] = gelu(a[i])                              (op 0; b is bound but unread)
//   out[i] = a[i] + b[i]                             (op 1)
//   out[i] = a[i] + b[row * m + (offset + i) % m]    (op 2; b is the whole table)
// `offset` is the index of this chunk's first element in the whole of a.

struct Params {
    len: u32,
    op: u32,
    m: u32,
    row: u32,
    offset: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const OP_GELU: u32 = 0u;
const OP_ADD: u32 = 1u;
const OP_ADD_ROW: u32 = 2u;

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
    } else if (p.op == OP_ADD) {
        out[i] = a[i] + b[i];
    } else {
        out[i] = a[i] + b[p.row * p.m + (p.offset + i) % p.m];
    }
}
