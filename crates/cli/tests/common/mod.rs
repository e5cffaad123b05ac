//! What every end-to-end test of the `rivulet` binary uses.
// Each test crate uses a different part of this module.
#![allow(dead_code)]

use std::process::Command;

/// The binary, on 2 threads.
pub fn rivulet() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_rivulet"));
    c.env("RAYON_NUM_THREADS", "2");
    c
}

/// Runs the binary; (success, stdout + stderr).
pub fn run(args: &[&str]) -> (bool, String) {
    let out = rivulet().args(args).output().expect("run rivulet");
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}
