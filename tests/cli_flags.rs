//! One dialect across the tool, read from every command's `--help`: one flag name per concept
//! (the names the tool once had are hidden aliases for one release, shown nowhere and still
//! taken), one value name per flag wherever it appears, and `teleop` being the node binaries
//! and netem (`teleop slave-node --help` is `slave-node --help`).

use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;

use crate::util::bin;

/// Names replaced by one name per concept: (old, new). The old ones are hidden aliases.
const RENAMED: &[(&str, &str)] = &[
    ("--sensor-age", "--sensor-age-periods"),
    ("--view-ws", "--ws"),
    ("--out", "--output"),
    ("--master-calibration", "--calibration"),
    ("--seconds", "--duration"),
    ("--train-seconds", "--train-duration"),
    ("--test-seconds", "--test-duration"),
    ("--t1", "--delay"),
    ("--t2", "--delay"),
];

/// Flags whose value is of another kind in some commands, with the kinds each may take: a
/// node's `--listen` is a Zenoh endpoint, a rig's a plain UDP address; an `--output` is a file,
/// or a folder where a command writes several files.
const VALUE_KINDS: &[(&str, &[&str])] = &[
    ("--listen", &["ENDPOINT", "IP:PORT"]),
    ("--output", &["FILE", "DIR"]),
];

/// A program and the words before its flags (`teleop plant serve`).
type Cmd = (String, Vec<String>);

fn help(cmd: &Cmd) -> String {
    let out = Command::new(bin(&cmd.0))
        .args(&cmd.1)
        .arg("--help")
        .output()
        .unwrap();
    assert!(out.status.success(), "{cmd:?} --help: {out:?}");
    String::from_utf8(out.stdout).unwrap()
}

/// The subcommands a help text lists under `Commands:` (not `help`).
fn subcommands(text: &str) -> Vec<String> {
    text.lines()
        .skip_while(|l| !l.starts_with("Commands:"))
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .filter_map(|l| l.split_whitespace().next())
        .filter(|w| *w != "help")
        .map(str::to_string)
        .collect()
}

/// Every command of the tool: `teleop`'s (recursively), the nodes' and netem's.
fn commands() -> Vec<(Cmd, String)> {
    let mut out = vec![];
    let mut todo: Vec<Cmd> = ["teleop", "slave-node", "master-node", "netem"]
        .iter()
        .map(|p| (p.to_string(), vec![]))
        .collect();
    while let Some(cmd) = todo.pop() {
        let text = help(&cmd);
        for sub in subcommands(&text) {
            // `teleop slave-node` is the slave-node binary, read as such.
            if cmd.0 == "teleop" && ["slave-node", "master-node", "netem"].contains(&sub.as_str()) {
                continue;
            }
            let mut words = cmd.1.clone();
            words.push(sub);
            todo.push((cmd.0.clone(), words));
        }
        out.push((cmd, text));
    }
    out
}

/// The long flags of a help text, with their value names (`None`: a switch).
fn flags(text: &str) -> BTreeMap<String, Option<String>> {
    let mut out = BTreeMap::new();
    for line in text.lines() {
        let l = line.trim_start();
        // `-h, --help`: the long name after the short one.
        let l = match l.get(2..4) {
            Some(", ") if l.starts_with('-') && !l.starts_with("--") => &l[4..],
            _ => l,
        };
        let Some(rest) = l.strip_prefix("--") else {
            continue;
        };
        let name: String = rest
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
            .collect();
        let after = &rest[name.len()..];
        let value = after
            .strip_prefix(' ')
            .or_else(|| after.strip_prefix('='))
            .and_then(|v| v.strip_prefix('<'))
            .and_then(|v| v.split('>').next())
            .map(str::to_string);
        out.insert(format!("--{name}"), value);
    }
    out
}

#[test]
fn one_flag_name_per_concept_across_every_command() {
    let cmds = commands();
    assert!(cmds.len() > 15, "{} commands found", cmds.len());
    // flag → value name → the commands that use it so.
    let mut uses: BTreeMap<String, BTreeMap<Option<String>, BTreeSet<String>>> = BTreeMap::new();
    for ((program, words), text) in &cmds {
        let who = [program.clone()]
            .into_iter()
            .chain(words.clone())
            .collect::<Vec<_>>()
            .join(" ");
        for (flag, value) in flags(text) {
            let old = RENAMED.iter().find(|(o, _)| *o == flag);
            assert!(
                old.is_none(),
                "`{who} --help` shows {flag}, whose name is now {}",
                old.unwrap().1
            );
            uses.entry(flag)
                .or_default()
                .entry(value)
                .or_default()
                .insert(who.clone());
        }
    }
    let mixed: Vec<String> = uses
        .iter()
        .filter(|(flag, by_value)| {
            let kinds = VALUE_KINDS.iter().find(|(f, _)| f == flag).map(|(_, k)| *k);
            match kinds {
                Some(k) => by_value
                    .keys()
                    .any(|v| !v.as_deref().is_some_and(|v| k.contains(&v))),
                None => by_value.len() > 1,
            }
        })
        .map(|(flag, by_value)| format!("{flag}: {by_value:?}"))
        .collect();
    assert!(
        mixed.is_empty(),
        "flags that take different values across the tool:\n{}",
        mixed.join("\n")
    );
    // The concepts the issue found named twice are each one flag now.
    for name in [
        "--sensor-age-periods",
        "--ws",
        "--calibration",
        "--duration",
        "--delay",
    ] {
        assert!(uses.contains_key(name), "no command has {name}");
    }
}

#[test]
fn the_old_names_are_still_taken_for_one_release() {
    // Each parse stops at --help once the flags before it were accepted (an unknown one is
    // exit 2 before that).
    for args in [
        &["stability", "--slave", "--sensor-age", "1", "--help"][..],
        &["stability", "--t1", "0.8", "--t2", "0.7", "--help"],
        &["demo", "--view-ws", "127.0.0.1:0", "--out", "d", "--help"],
        &["sim", "--master-calibration", "c.json", "--help"],
        &["generate", "sawtooth", "--seconds", "1", "--help"],
        &[
            "hysteresis",
            "report",
            "--train-seconds",
            "5",
            "--test-seconds",
            "5",
            "--help",
        ],
    ] {
        let out = Command::new(bin("teleop")).args(args).output().unwrap();
        assert!(
            out.status.success(),
            "teleop {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

#[test]
fn teleop_is_the_node_binaries_and_netem_too() {
    for name in ["slave-node", "master-node", "netem"] {
        let direct = Command::new(bin(name)).arg("--help").output().unwrap();
        let through = Command::new(bin("teleop"))
            .args([name, "--help"])
            .output()
            .unwrap();
        assert!(
            through.status.success(),
            "teleop {name} --help: {through:?}"
        );
        assert_eq!(
            String::from_utf8_lossy(&direct.stdout),
            String::from_utf8_lossy(&through.stdout),
            "teleop {name} --help"
        );
        // Bad input is refused by the program itself, with its own name.
        let bad = Command::new(bin("teleop"))
            .args([name, "--no-such-flag"])
            .output()
            .unwrap();
        assert_eq!(bad.status.code(), Some(2), "{bad:?}");
        let err = String::from_utf8_lossy(&bad.stderr);
        assert!(err.starts_with(name), "{err}");
    }
}
