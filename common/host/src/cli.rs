//! Process setup for the command-line tools.

/// Restores the default disposition of `SIGPIPE` (terminate quietly), so that `swabctl status | head`
/// ends when `head` closes the pipe instead of failing on a write error. Rust's runtime ignores SIGPIPE;
/// a CLI whose output is piped wants the Unix default. Call first thing in `main`; a no-op off Unix.
pub fn restore_sigpipe() {
    #[cfg(unix)]
    // SAFETY: `signal` with `SIG_DFL` installs no handler; it only sets the process's disposition of
    // SIGPIPE, which no other part of the program changes.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// Every subcommand and argument of `cmd` (recursively) that has no help text, as `swabctl round
/// dispatch --max-cells`: what each binary's help test asserts is empty. Clap's own `--help`, `--version`
/// and `help` subcommand are documented by clap.
pub fn undocumented(cmd: &clap::Command) -> Vec<String> {
    fn walk(cmd: &clap::Command, path: &str, top: bool, out: &mut Vec<String>) {
        if !top && cmd.get_about().is_none() && cmd.get_long_about().is_none() {
            out.push(format!("{path} (subcommand)"));
        }
        for arg in cmd.get_arguments() {
            if arg.get_help().is_none() && arg.get_long_help().is_none() {
                let name =
                    arg.get_long().map(|l| format!("--{l}")).unwrap_or_else(|| arg.get_id().to_string());
                out.push(format!("{path} {name}"));
            }
        }
        // Clap's `help` subcommand mirrors the tree without texts of its own.
        for sub in cmd.get_subcommands().filter(|s| s.get_name() != "help") {
            walk(sub, &format!("{path} {}", sub.get_name()), false, out);
        }
    }
    let mut cmd = cmd.clone();
    cmd.build();
    let mut out = Vec::new();
    walk(&cmd, cmd.get_name(), true, &mut out);
    out
}

/// The help test of every binary: panics naming each subcommand and argument of `cmd` left without help
/// text ([`undocumented`]), after clap's own consistency check of the tree.
pub fn assert_documented(cmd: &clap::Command) {
    cmd.clone().debug_assert();
    let missing = undocumented(cmd);
    assert!(missing.is_empty(), "{} without help text: {missing:#?}", cmd.get_name());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn undocumented_names_each_bare_arg_and_subcommand() {
        let cmd = clap::Command::new("tool")
            .about("a tool")
            .arg(clap::Arg::new("verbose").long("verbose").help("louder"))
            .subcommand(
                clap::Command::new("go")
                    .arg(clap::Arg::new("speed").long("speed"))
                    .arg(clap::Arg::new("target").help("where")),
            );
        assert_eq!(undocumented(&cmd), ["tool go (subcommand)", "tool go --speed"]);
        let documented = clap::Command::new("tool").subcommand(
            clap::Command::new("go").about("goes").arg(clap::Arg::new("x").long("x").help("x, m")),
        );
        assert!(undocumented(&documented).is_empty(), "{:?}", undocumented(&documented));
        assert_documented(&documented);
        let caught =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| assert_documented(&cmd))).unwrap_err();
        let text = caught.downcast_ref::<String>().cloned().unwrap_or_default();
        assert!(text.contains("tool go --speed") && text.contains("tool go (subcommand)"), "{text}");
    }
}
