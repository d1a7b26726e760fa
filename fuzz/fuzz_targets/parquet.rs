#![no_main]

// rci-data turns a panic of the parquet crate's footer decoder into an error
// (catch_unwind); libfuzzer-sys's panic hook would abort first and report it as a crash. A
// silent hook keeps that path an error here too, while a panic nothing catches still
// unwinds into libFuzzer's frame, aborts, and is reported.
static QUIET: std::sync::Once = std::sync::Once::new();

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    QUIET.call_once(|| std::panic::set_hook(Box::new(|_| {})));
    rci_fuzz::parquet(data)
});
