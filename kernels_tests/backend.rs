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
        assert_eq!(dev.backend_name(), "fallback");
        assert!(dev.gpu().unwrap().summary().is_software());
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
