// Gather and scatter of token rows of width d.
//   gather:  out[r, :] = src[idx[r], :]   (idx[r] >= src_rows gives a zero row)
//   scatter: out[idx[r], :] = src[r, :]   (out cleared first by the host; idx distinct;
//                                          idx[r] >= out_rows drops the row)

struct Params {
    rows: u32,      // rows of idx (= rows of out for gather, of src for scatter)
    d: u32,
    limit: u32,     // rows of src (gather) or of out (scatter)
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read> idx: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

fn flat_id(lid: vec3<u32>, wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return (wid.x + wid.y * nwg.x) * 256u + lid.x;
}

@compute @workgroup_size(256)
fn gather(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = flat_id(lid, wid, nwg);
    if (i >= p.rows * p.d) {
        return;
    }
    let r = i / p.d;
    let c = i % p.d;
    let s = idx[r];
    var v = 0.0;
    if (s < p.limit) {
        v = src[s * p.d + c];
    }
    out[i] = v;
}

@compute @workgroup_size(256)
fn scatter(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = flat_id(lid, wid, nwg);
    if (i >= p.rows * p.d) {
        return;
    }
    let r = i / p.d;
    let c = i % p.d;
    let t = idx[r];
    if (t < p.limit) {
        out[t * p.d + c] = src[i];
    }
}
