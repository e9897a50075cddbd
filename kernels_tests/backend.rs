//! Backend selection (SPEC section 2).

use unshuffle::{BackendKind, Device};

#[test]
fn auto_never_picks_the_software_adapter() {
    let dev = Device::open(BackendKind::Auto, None).unwrap();
    assert_ne!(dev.backend_name(), "fallback", "{}", dev.describe());
}

#[test]
fn a_missing_named_adapter_is_an_error_that_lists_what_was_found() {
    let err = Device::open(BackendKind::Gpu, Some("no-such-adapter-xyz"))
        .err()
        .expect("a named adapter that does not exist");
    let msg = err.to_string();
    assert!(
        msg.contains("no-such-adapter-xyz") && msg.contains("found"),
        "{msg}"
    );
}

#[test]
fn fallback_reports_a_software_adapter() {
    if let Some(dev) = crate::common::fallback() {
        // Under UNSHUFFLE_TEST_GPU=1 the suite's adapter is the hardware one.
        let hardware = std::env::var("UNSHUFFLE_TEST_GPU").is_ok_and(|v| v == "1");
        assert_eq!(
            dev.backend_name(),
            if hardware { "gpu" } else { "fallback" }
        );
        assert_eq!(dev.gpu().unwrap().summary().is_software(), !hardware);
    }
}

#[test]
fn backend_names_parse() {
    for (s, k) in [
        ("auto", BackendKind::Auto),
        ("GPU", BackendKind::Gpu),
        ("fallback", BackendKind::Fallback),
        ("cpu", BackendKind::Cpu),
    ] {
        assert_eq!(s.parse::<BackendKind>().unwrap(), k);
    }
    assert!("tpu".parse::<BackendKind>().is_err());
}

/// A GPU fault (here an injected failed map, as a lost device gives) is an error that says
/// what to do, never a panic; the device stays failed, so later readbacks are refused too.
#[test]
fn a_failed_readback_is_an_error_not_a_panic() {
    let Some(dev) = crate::common::fresh_fallback() else {
        return;
    };
    let t = dev.upload(&[1.0f32, 2.0], &[2]).unwrap();
    assert_eq!(dev.to_vec(&t).unwrap(), [1.0, 2.0]);
    dev.gpu().unwrap().inject_map_failure();
    let err = dev.to_vec(&t).unwrap_err().to_string();
    assert!(err.contains("injected fault"), "{err}");
    assert!(err.contains("--backend cpu"), "{err}");
    assert!(dev.to_vec(&t).is_err());
}

/// A real validation error (a dispatch of more workgroups than the device allows) is caught
/// by the submission's error scope: the readback's error names the kernel, and the device
/// stays failed.
#[test]
fn a_refused_dispatch_is_an_error_naming_its_kernel() {
    use unshuffle::gpu::{Access, BufferRange, Kernel};
    static FILL: Kernel = Kernel {
        shader: &unshuffle::shaders::FILL,
        entry: "fill",
        bindings: &[Access::ReadWrite],
    };
    let Some(dev) = crate::common::fresh_fallback() else {
        return;
    };
    let ctx = dev.gpu().unwrap();
    let buffer = ctx.lease(1024);
    let range = BufferRange::whole(buffer.buffer(), 1024);
    let too_many = ctx.limits().max_compute_workgroups_per_dimension + 1;
    ctx.dispatch(
        &FILL,
        &[256u32, 0],
        std::slice::from_ref(&range),
        [too_many, 1, 1],
    );
    let err = ctx.read(&range).unwrap_err().to_string();
    assert!(err.contains("a submission of"), "{err}");
    assert!(err.contains("fill"), "{err}");
    assert!(err.contains("--backend cpu"), "{err}");
    assert!(ctx.read(&range).is_err());
}

/// An allocation the device refuses (a buffer over its largest size) is an error naming the
/// allocation, at the next readback.
#[test]
fn a_refused_allocation_is_an_error_naming_it() {
    let Some(dev) = crate::common::fresh_fallback() else {
        return;
    };
    let ctx = dev.gpu().unwrap();
    let too_big = ctx.limits().max_buffer_size + 1;
    let _buffer = ctx.lease(too_big);
    let t = dev.upload(&[1.0f32], &[1]).unwrap();
    let err = dev.to_vec(&t).unwrap_err().to_string();
    assert!(err.contains("allocating a buffer of"), "{err}");
}
