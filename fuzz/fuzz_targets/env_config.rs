#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| rci_fuzz::env_config(data));
