//! Every WGSL program parses and validates with naga, and every file in shaders/ is used.

use unshuffle::shaders::{ALL, HELPERS};

#[test]
fn every_shader_parses_and_validates() {
    for shader in ALL {
        let module = naga::front::wgsl::parse_str(shader.source)
            .unwrap_or_else(|e| panic!("{}: {}", shader.name, e.emit_to_string(shader.source)));
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::default(),
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("{}: {e:?}", shader.name));
    }
}

#[test]
fn every_file_in_shaders_is_a_program_or_a_helper() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/shaders");
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let stem = path.file_stem().unwrap().to_string_lossy().to_string();
        assert_eq!(path.extension().unwrap(), "wgsl", "{path:?}");
        assert!(
            ALL.iter().any(|s| s.name == stem) || HELPERS.contains(&stem.as_str()),
            "{path:?} is neither compiled nor listed as a helper"
        );
    }
}

/// Every program has one uniform struct at binding 0, the one dispatch checks the host's
/// parameter struct against.
#[test]
fn every_shader_has_one_uniform_struct_naga_can_size() {
    for shader in ALL {
        let size = shader.uniform_size().unwrap();
        assert!(size >= 4 && size % 4 == 0, "{}: {size} bytes", shader.name);
    }
}

/// A Rust parameter struct that does not match its WGSL twin's size is refused at dispatch
/// (every kernel test on the software adapter runs this check on its own struct).
#[test]
fn a_parameter_struct_of_the_wrong_size_is_refused_at_dispatch() {
    use unshuffle::gpu::{Access, BufferRange, Kernel};
    let Some(dev) = crate::common::fresh_fallback() else {
        return;
    };
    let ctx = dev.gpu().unwrap();
    let kernel = Kernel {
        shader: &unshuffle::shaders::FILL,
        entry: "fill",
        bindings: &[Access::ReadWrite],
    };
    let buffer = ctx.lease(64);
    let range = BufferRange::whole(buffer.buffer(), 64);
    let wrong = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        ctx.dispatch(
            &kernel,
            &[16u32, 7, 0],
            std::slice::from_ref(&range),
            [1, 1, 1],
        )
    }))
    .unwrap_err();
    let msg = wrong.downcast_ref::<String>().unwrap();
    assert!(
        msg.contains(
            "fill::fill: the host's parameters are 12 bytes, the shader's uniform struct 8"
        ),
        "{msg}"
    );
    ctx.dispatch(&kernel, &[16u32, 7], &[range], [1, 1, 1]);
    ctx.submit();
    ctx.wait();
}
