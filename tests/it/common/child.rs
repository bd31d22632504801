//! Tests that need a process of their own, run as a child of this test binary.
//!
//! The integration tests share one process, but some state belongs to the process: PoCL reads
//! `POCL_DEVICES` once, when OpenCL is first opened; renderers read `DRR_TRACE` when they are
//! built, so a test that set it
//! would reach the renderers of tests beside it (and `set_var` while other threads read the
//! environment is undefined behaviour); the resident set counts every test's memory. Such a
//! test starts with [`in_child!`]: in the shared process that runs the same test again, alone,
//! in a new process of this binary with the given variables set from its start, asserts that
//! it ran and passed, and returns false (the test returns); in the child it returns true and
//! the test goes on.

use std::process::Command;

/// Set in a child to the path of the one test it runs.
const CHILD_ENV: &str = "IT_CHILD_TEST";

/// True in the child that runs `test` (its path in this binary, `module::name`). Elsewhere:
/// runs `test` in a child with `env` and fails unless it passed.
pub fn in_child_for(test: &str, env: &[(&str, &str)]) -> bool {
    if std::env::var(CHILD_ENV).as_deref() == Ok(test) {
        return true;
    }
    let out = Command::new(std::env::current_exe().expect("the path of this test binary"))
        .args([test, "--exact", "--test-threads", "1"])
        .env(CHILD_ENV, test)
        .envs(env.iter().copied())
        .output()
        .expect("start this test binary again");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    // "1 passed": a name that matched no test would pass with 0.
    assert!(
        out.status.success() && text.contains("test result: ok. 1 passed"),
        "{test} with {env:?}, in a process of its own:\n{text}"
    );
    false
}

/// `in_child!(&[("VAR", "value")])` at the start of a test: see the module's documentation.
/// The test's path comes from a function defined inside it, so it cannot go stale.
macro_rules! in_child {
    ($env:expr) => {{
        fn here() {}
        let path = std::any::type_name_of_val(&here);
        // `it::module::test::here`: drop the crate and `here`.
        let test = path
            .split_once("::")
            .and_then(|(_, p)| p.strip_suffix("::here"))
            .expect("a test path");
        $crate::common::child::in_child_for(test, $env)
    }};
}
pub(crate) use in_child;
