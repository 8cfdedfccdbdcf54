//! Checks of the files in deploy/: the zenoh configurations parse and hold
//! the settings curio relies on, the systemd units pass `systemd-analyze
//! verify` and start the right command lines, and `deploy/netns-cluster.sh`
//! starts everyone in their namespace and cleans up however it ends.

mod util;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::thread;
use std::time::{Duration, Instant};

use serde_json::Value;

// ---------------------------------------------------------------------------
// zenoh configurations

/// Turns the JSON5 the deploy files are written in into JSON: `//` and
/// `/* */` comments, unquoted keys and trailing commas. Any other JSON5
/// feature (single quotes, hexadecimal or signed numbers, `Infinity`) is an
/// error rather than something passed on unchecked, so that a file this
/// does not understand fails the test instead of being half-read.
fn json5_to_json(src: &str) -> Result<String, String> {
    let chars: Vec<char> = src.chars().collect();
    let mut out = String::with_capacity(src.len());
    let mut i = 0;
    let line_of = |i: usize| chars[..i].iter().filter(|&&c| c == '\n').count() + 1;
    while i < chars.len() {
        let c = chars[i];
        match c {
            '"' => {
                let start = i;
                out.push('"');
                i += 1;
                loop {
                    match chars.get(i) {
                        None => return Err(format!("line {}: unterminated string", line_of(start))),
                        Some('\\') => {
                            out.push('\\');
                            out.push(*chars.get(i + 1).ok_or("unterminated escape")?);
                            i += 2;
                        }
                        Some('"') => {
                            out.push('"');
                            i += 1;
                            break;
                        }
                        Some('\n') => return Err(format!("line {}: line break in a string", line_of(i))),
                        Some(&other) => {
                            out.push(other);
                            i += 1;
                        }
                    }
                }
            }
            '/' if chars.get(i + 1) == Some(&'/') => {
                while i < chars.len() && chars[i] != '\n' {
                    i += 1;
                }
            }
            '/' if chars.get(i + 1) == Some(&'*') => {
                let start = i;
                i += 2;
                loop {
                    if i + 1 >= chars.len() {
                        return Err(format!("line {}: unterminated comment", line_of(start)));
                    }
                    if chars[i] == '*' && chars[i + 1] == '/' {
                        i += 2;
                        break;
                    }
                    i += 1;
                }
            }
            '}' | ']' => {
                let kept = out.trim_end().len();
                out.truncate(kept);
                if out.ends_with(',') {
                    out.pop();
                }
                out.push(c);
                i += 1;
            }
            '0' if chars.get(i + 1).is_some_and(|n| *n == 'x' || *n == 'X') => {
                return Err(format!("line {}: hexadecimal numbers are not read", line_of(i)));
            }
            c if c.is_ascii_digit() || c == '-' => {
                // A number, copied for serde_json to judge.
                while i < chars.len() && (chars[i].is_ascii_digit() || "-+.eE".contains(chars[i])) {
                    out.push(chars[i]);
                    i += 1;
                }
            }
            c if c.is_ascii_alphabetic() || c == '_' || c == '$' => {
                let start = i;
                while i < chars.len()
                    && (chars[i].is_ascii_alphanumeric() || chars[i] == '_' || chars[i] == '$')
                {
                    i += 1;
                }
                let word: String = chars[start..i].iter().collect();
                let mut j = i;
                while j < chars.len() && chars[j].is_whitespace() {
                    j += 1;
                }
                if chars.get(j) == Some(&':') {
                    out.push('"');
                    out.push_str(&word);
                    out.push('"');
                } else if matches!(word.as_str(), "true" | "false" | "null") {
                    out.push_str(&word);
                } else {
                    return Err(format!(
                        "line {}: `{word}` is neither a key nor true, false or null",
                        line_of(start)
                    ));
                }
            }
            '\'' | '+' => {
                return Err(format!("line {}: `{c}` is JSON5 this check does not read", line_of(i)));
            }
            _ => {
                out.push(c);
                i += 1;
            }
        }
    }
    Ok(out)
}

fn parse_json5(src: &str) -> Result<Value, String> {
    let json = json5_to_json(src)?;
    serde_json::from_str(&json).map_err(|e| format!("{e}"))
}

#[test]
fn json5_reader_reads_comments_bare_keys_and_trailing_commas() {
    let v = parse_json5(
        r#"// a comment
        {
          mode: "router", /* inline */ "quoted": 1,
          list: ["a//b", "c\"d",],
          nested: { enabled: false, n: -3.5e2, },
        }"#,
    )
    .unwrap();
    assert_eq!(v["mode"], "router");
    assert_eq!(v["quoted"], 1);
    assert_eq!(v["list"], serde_json::json!(["a//b", "c\"d"]));
    assert_eq!(v["nested"]["enabled"], false);
    assert_eq!(v["nested"]["n"], -350.0);
}

#[test]
fn json5_reader_refuses_what_it_does_not_read() {
    for bad in [
        "{ a: 'single' }",
        "{ a: 0x10 }",
        "{ a: +1 }",
        "{ a: Infinity }",
        "{ a: 1 /* open",
        "{ a: \"open }",
        "{ a: 1 b: 2 }",
        "{ a: 1,, }",
    ] {
        assert!(parse_json5(bad).is_err(), "accepted {bad:?}");
    }
}

fn deploy_dir() -> PathBuf {
    util::root().join("deploy")
}

fn zenoh_configs() -> Vec<(String, Value)> {
    let dir = deploy_dir().join("zenoh");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|entry| entry.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "json5"))
        .collect();
    files.sort();
    files
        .iter()
        .map(|path| {
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            let src = std::fs::read_to_string(path).unwrap();
            let value = parse_json5(&src).unwrap_or_else(|e| panic!("{name}: {e}"));
            (name, value)
        })
        .collect()
}

/// The value at a `/`-separated path, or a panic naming the file and path.
fn at<'a>(file: &str, v: &'a Value, path: &str) -> &'a Value {
    let mut cur = v;
    for part in path.split('/') {
        cur = cur.get(part).unwrap_or_else(|| panic!("{file}: no `{path}`"));
    }
    cur
}

fn strings<'a>(file: &str, v: &'a Value, path: &str) -> Vec<&'a str> {
    at(file, v, path)
        .as_array()
        .unwrap_or_else(|| panic!("{file}: `{path}` is not a list"))
        .iter()
        .map(|s| s.as_str().unwrap_or_else(|| panic!("{file}: `{path}` holds a non-string")))
        .collect()
}

#[test]
fn zenoh_configs_parse_and_hold_the_settings_curio_relies_on() {
    let configs = zenoh_configs();
    let names: Vec<&str> = configs.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["learner-tls.json5", "learner.json5", "worker-tls.json5", "worker.json5"]);
    for (file, v) in &configs {
        let file = file.as_str();
        let learner = file.starts_with("learner");
        assert_eq!(at(file, v, "mode"), if learner { "router" } else { "client" }, "{file}");
        assert_eq!(at(file, v, "scouting/multicast/enabled"), false, "{file}");
        assert_eq!(at(file, v, "scouting/gossip/enabled"), false, "{file}");
        assert_eq!(at(file, v, "transport/link/tx/lease"), 3000, "{file}");
        assert_eq!(at(file, v, "transport/link/tx/keep_alive"), 4, "{file}");
        assert_eq!(at(file, v, "transport/link/rx/max_message_size"), (64 << 20) + (64 << 10), "{file}");
        let tls = file.ends_with("-tls.json5");
        let scheme = if tls { "tls/" } else { "tcp/" };
        if learner {
            let listen = strings(file, v, "listen/endpoints");
            assert_eq!(listen, [format!("{scheme}0.0.0.0:7447")], "{file}");
        } else {
            let connect = strings(file, v, "connect/endpoints");
            assert!(connect.len() == 1 && connect[0].starts_with(scheme), "{file}: {connect:?}");
            for key in ["period_init_ms", "period_max_ms"] {
                let ms = at(file, v, &format!("connect/retry/{key}")).as_u64().unwrap();
                assert!((200..=500).contains(&ms), "{file}: connect/retry/{key} = {ms}");
            }
        }
        if tls {
            assert_eq!(strings(file, v, "transport/link/protocols"), ["tls"], "{file}");
            let side = if learner { "listen" } else { "connect" };
            for key in [
                "root_ca_certificate".to_owned(),
                format!("{side}_certificate"),
                format!("{side}_private_key"),
            ] {
                let path = at(file, v, &format!("transport/link/tls/{key}")).as_str().unwrap();
                assert!(path.starts_with("/etc/curio/"), "{file}: {key} = {path}");
            }
            // Both sides: a client sends its certificate only with mTLS on.
            assert_eq!(at(file, v, "transport/link/tls/enable_mtls"), true, "{file}");
            if learner {
                assert!(at(file, v, "transport/auth/usrpwd/dictionary_file").is_string(), "{file}");
                check_acl(file, at(file, v, "access_control"));
            } else {
                assert_eq!(at(file, v, "transport/link/tls/verify_name_on_connect"), true, "{file}");
                assert_eq!(at(file, v, "transport/auth/usrpwd/user"), "curio-worker", "{file}");
                assert!(at(file, v, "transport/auth/usrpwd/password").is_string(), "{file}");
            }
        } else {
            assert!(v.get("access_control").is_none(), "{file}: an ACL without authentication names nobody");
        }
    }
}

/// The ACL denies by default, every reference resolves, and what workers
/// may send is confined to their own part of the key space.
fn check_acl(file: &str, acl: &Value) {
    const MESSAGES: [&str; 9] = [
        "put",
        "delete",
        "declare_subscriber",
        "query",
        "reply",
        "declare_queryable",
        "liveliness_token",
        "liveliness_query",
        "declare_liveliness_subscriber",
    ];
    assert_eq!(acl["enabled"], true, "{file}");
    assert_eq!(acl["default_permission"], "deny", "{file}");
    let rules = acl["rules"].as_array().unwrap();
    let mut rule_ids = BTreeSet::new();
    for rule in rules {
        let id = rule["id"].as_str().unwrap();
        assert!(rule_ids.insert(id), "{file}: rule `{id}` twice");
        assert_eq!(rule["permission"], "allow", "{file}: rule `{id}`");
        for m in strings(file, rule, "messages") {
            assert!(MESSAGES.contains(&m), "{file}: rule `{id}`: unknown message `{m}`");
        }
        let flows = strings(file, rule, "flows");
        assert!(flows.iter().all(|f| ["ingress", "egress"].contains(f)), "{file}: rule `{id}`: {flows:?}");
        for k in strings(file, rule, "key_exprs") {
            assert!(k.starts_with("curio/*/"), "{file}: rule `{id}`: key `{k}` outside curio/<run>/");
        }
        // Nothing a client sends may reach the learner's side of the key space.
        if flows.contains(&"ingress") && strings(file, rule, "messages").contains(&"put") {
            assert_eq!(strings(file, rule, "key_exprs"), ["curio/*/up/*"], "{file}: rule `{id}`");
        }
    }
    let subject_ids: BTreeSet<&str> =
        acl["subjects"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap()).collect();
    let mut used = BTreeSet::new();
    for policy in acl["policies"].as_array().unwrap() {
        for r in strings(file, policy, "rules") {
            assert!(rule_ids.contains(r), "{file}: policy names an unknown rule `{r}`");
            used.insert(r);
        }
        for s in strings(file, policy, "subjects") {
            assert!(subject_ids.contains(s), "{file}: policy names an unknown subject `{s}`");
        }
    }
    assert_eq!(used, rule_ids, "{file}: rules no policy uses");
}

// ---------------------------------------------------------------------------
// systemd units

const UNITS: [&str; 2] = ["curio-learner.service", "curio-worker@.service"];

/// `program` if it is on the PATH.
fn on_path(program: &str) -> Option<PathBuf> {
    std::env::var_os("PATH")?.to_str()?.split(':').map(|d| Path::new(d).join(program)).find(|p| p.is_file())
}

/// `systemd-analyze verify` of `units` in `dir`: its complaints (a failed
/// exit, or any line about these units, since it reports many mistakes,
/// such as unknown keys or values, as warnings and still exits 0).
fn verify(analyze: &Path, dir: &Path, units: &[&str]) -> Vec<String> {
    let out = Command::new(analyze)
        .arg("verify")
        .arg("--man=no")
        .args(units.iter().map(|u| dir.join(u)))
        .output()
        .expect("run systemd-analyze");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    let mut problems: Vec<String> = text
        .lines()
        .filter(|l| l.contains("curio-") || l.contains(&*dir.to_string_lossy()))
        .map(str::to_owned)
        .collect();
    if !out.status.success() {
        problems.push(format!("systemd-analyze verify exited with {}: {text}", out.status));
    }
    problems
}

fn copy_units(to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for unit in UNITS {
        std::fs::copy(deploy_dir().join("systemd").join(unit), to.join(unit)).unwrap();
    }
}

/// A lint: `systemd-analyze verify` of both units (the worker's template
/// through an instance). Where systemd-analyze is not installed it is
/// skipped, saying so on stderr; the unit's command lines are checked by
/// `learner_unit_runs_or_resumes_and_worker_unit_passes_its_settings`,
/// which does not need systemd.
#[test]
fn systemd_units_pass_systemd_analyze_verify_and_broken_ones_fail_it() {
    let Some(analyze) = on_path("systemd-analyze") else {
        eprintln!("skipped: systemd-analyze is not on the PATH (install systemd to lint the units)");
        return;
    };
    let scratch = util::Scratch::new("units");
    let good = scratch.path("good");
    copy_units(&good);
    let instances = ["curio-learner.service", "curio-worker@1.service"];
    let problems = verify(&analyze, &good, &instances);
    assert!(problems.is_empty(), "systemd-analyze verify: {problems:#?}");

    // The lint can fail: each of these mistakes is reported.
    for (i, (unit, from, to)) in [
        ("curio-learner.service", "ExecStart=/bin/sh", "ExecStart=/nonexistent/sh"),
        ("curio-worker@.service", "Restart=always", "Restart=sometimes"),
        ("curio-worker@.service", "RestartSec=2s", "RestartSecs=2s"),
        ("curio-learner.service", "[Service]", "[Servce]"),
    ]
    .into_iter()
    .enumerate()
    {
        let dir = scratch.path(&format!("broken-{i}"));
        copy_units(&dir);
        let text = std::fs::read_to_string(dir.join(unit)).unwrap();
        assert!(text.contains(from), "{unit} has no `{from}`");
        std::fs::write(dir.join(unit), text.replacen(from, to, 1)).unwrap();
        let problems = verify(&analyze, &dir, &instances);
        assert!(!problems.is_empty(), "systemd-analyze verify accepts `{to}` in {unit}");
    }
}

/// The `sh -c` script of a unit's ExecStart line as systemd hands it to
/// the shell: `$$` is a `$`, `%H` the host name and `%i` the instance.
fn exec_start_script(unit: &str, host: &str, instance: &str) -> String {
    let text = std::fs::read_to_string(deploy_dir().join("systemd").join(unit)).unwrap();
    let line =
        text.lines().find(|l| l.starts_with("ExecStart=")).unwrap_or_else(|| panic!("{unit}: no ExecStart"));
    let quoted = line.strip_prefix("ExecStart=/bin/sh -c '").unwrap_or_else(|| panic!("{unit}: {line}"));
    let script = quoted.strip_suffix('\'').unwrap_or_else(|| panic!("{unit}: {line}"));
    assert!(!script.contains('\'') && !script.contains('\\'), "{unit}: quoting this check does not read");
    script.replace("$$", "$").replace("%H", host).replace("%i", instance)
}

/// Runs a unit's ExecStart script with stub programs in place of `curio`
/// and `curio-worker` (each prints its name and arguments, one a line) and
/// `env` as the environment file's settings.
fn run_exec_start(unit: &str, stubs: &Path, env: &[(&str, &str)]) -> Vec<String> {
    let script = exec_start_script(unit, "node7", "3")
        .replace("/usr/local/bin/curio-worker", &stubs.join("curio-worker").to_string_lossy())
        .replace("/usr/local/bin/curio ", &format!("{} ", stubs.join("curio").display()));
    assert!(!script.contains("/usr/local/bin"), "{unit}: a program this check does not stub: {script}");
    let out = Command::new("/bin/sh")
        .arg("-c")
        .arg(&script)
        .env_clear()
        .env("PATH", "/usr/bin:/bin")
        .envs(env.iter().copied())
        .output()
        .unwrap();
    assert!(out.status.success(), "{unit}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).lines().map(str::to_owned).collect()
}

#[test]
fn learner_unit_runs_or_resumes_and_worker_unit_passes_its_settings() {
    let scratch = util::Scratch::new("exec-start");
    let stubs = scratch.path("bin");
    std::fs::create_dir_all(&stubs).unwrap();
    for name in ["curio", "curio-worker"] {
        let stub = stubs.join(name);
        std::fs::write(&stub, format!("#!/bin/sh\necho {name}\nfor a in \"$@\"; do echo \"$a\"; done\n"))
            .unwrap();
        std::fs::set_permissions(&stub, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    }
    let run_dir = scratch.path("runs/reaching");
    let run_dir = run_dir.to_str().unwrap();
    let learner_env = [
        ("CURIO_EXPERIMENT", "/etc/curio/experiments/reaching.toml"),
        ("CURIO_RUN_DIR", run_dir),
        ("CURIO_LISTEN", "tcp/0.0.0.0:7447"),
        ("CURIO_LEARNER_ARGS", "--workers 0 --min-workers 4"),
    ];
    let args = |list: &[&str]| list.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    // No run yet: the experiment starts.
    assert_eq!(
        run_exec_start("curio-learner.service", &stubs, &learner_env),
        args(&[
            "curio",
            "run",
            "/etc/curio/experiments/reaching.toml",
            "--out",
            run_dir,
            "--listen",
            "tcp/0.0.0.0:7447",
            "--workers",
            "0",
            "--min-workers",
            "4"
        ])
    );
    // A run directory: it continues.
    std::fs::create_dir_all(run_dir).unwrap();
    std::fs::write(Path::new(run_dir).join("config.toml"), "").unwrap();
    assert_eq!(
        run_exec_start("curio-learner.service", &stubs, &learner_env),
        args(&[
            "curio",
            "resume",
            run_dir,
            "--listen",
            "tcp/0.0.0.0:7447",
            "--workers",
            "0",
            "--min-workers",
            "4"
        ])
    );

    let worker_env = [("CURIO_CONNECT", "tls/learner.example.org:7447"), ("CURIO_TASK", "reaching")];
    let nproc = String::from_utf8(Command::new("nproc").output().unwrap().stdout).unwrap().trim().to_owned();
    assert_eq!(
        run_exec_start("curio-worker@.service", &stubs, &worker_env),
        args(&[
            "curio-worker",
            "--connect",
            "tls/learner.example.org:7447",
            "--task",
            "reaching",
            "--threads",
            &nproc,
            "--name",
            "node7-3"
        ])
    );
    let worker_env = [
        ("CURIO_CONNECT", "tcp/10.0.0.1:7447"),
        ("CURIO_TASK", "toy"),
        ("CURIO_THREADS", "6"),
        ("CURIO_RUN", "toy-2"),
        ("CURIO_WORKER_ARGS", "--zenoh-config /etc/curio/zenoh/worker.json5"),
    ];
    assert_eq!(
        run_exec_start("curio-worker@.service", &stubs, &worker_env),
        args(&[
            "curio-worker",
            "--connect",
            "tcp/10.0.0.1:7447",
            "--task",
            "toy",
            "--threads",
            "6",
            "--name",
            "node7-3",
            "--run",
            "toy-2",
            "--zenoh-config",
            "/etc/curio/zenoh/worker.json5"
        ])
    );
}

#[test]
fn worker_unit_does_not_restart_a_refused_worker() {
    let text = std::fs::read_to_string(deploy_dir().join("systemd/curio-worker@.service")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert!(lines.contains(&"Restart=always"));
    assert!(lines.contains(&"RestartPreventExitStatus=2 3 4"));
    assert!(lines.contains(&"EnvironmentFile=/etc/curio/worker.env"));
    let text = std::fs::read_to_string(deploy_dir().join("systemd/curio-learner.service")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert!(lines.contains(&"Restart=on-failure"));
    assert!(lines.contains(&"EnvironmentFile=/etc/curio/learner.env"));
    assert!(lines.contains(&"User=curio"));
}

// ---------------------------------------------------------------------------
// deploy/netns-cluster.sh

fn script() -> PathBuf {
    deploy_dir().join("netns-cluster.sh")
}

#[test]
fn netns_cluster_script_passes_bash_n_and_shellcheck() {
    let out = Command::new("bash").arg("-n").arg(script()).output().unwrap();
    assert!(out.status.success(), "bash -n: {}", String::from_utf8_lossy(&out.stderr));
    match on_path("shellcheck") {
        Some(shellcheck) => {
            let out = Command::new(shellcheck).arg(script()).output().unwrap();
            assert!(out.status.success(), "shellcheck: {}", String::from_utf8_lossy(&out.stdout));
        }
        None => eprintln!("shellcheck is not installed: only `bash -n` checked the script"),
    }
}

/// Stand-ins for `curio` and `curio-worker`: each appends
/// `<name> <namespace> <pid> <arguments>` to `$FAKE_LOG`, then sleeps; with
/// `FAKE_FINISH=1` the learner creates its `--out` directory and ends.
fn fake_bin(scratch: &util::Scratch) -> PathBuf {
    let dir = scratch.path("bin");
    std::fs::create_dir_all(&dir).unwrap();
    let fake = r#"#!/bin/sh
name=$(basename "$0")
echo "$name $(ip netns identify $$) $$ $*" >>"$FAKE_LOG"
if [ "$name" = curio ] && [ "${FAKE_FINISH:-}" = 1 ]; then
    while [ $# -gt 0 ]; do
        if [ "$1" = --out ]; then mkdir -p "$2"; fi
        shift
    done
    echo "final eval reward 1.0"
    exit 0
fi
exec sleep 60
"#;
    for name in ["curio", "curio-worker"] {
        std::fs::write(dir.join(name), fake).unwrap();
        std::fs::set_permissions(dir.join(name), std::os::unix::fs::PermissionsExt::from_mode(0o755))
            .unwrap();
    }
    dir
}

fn script_namespaces(pid: u32) -> Vec<String> {
    let out = Command::new("ip").args(["netns", "list"]).output().expect("run `ip netns list` (iproute2)");
    assert!(out.status.success(), "ip netns list needs root: {}", String::from_utf8_lossy(&out.stderr));
    let prefix = format!("curio-nc-{pid}-");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .filter(|n| n.starts_with(&prefix))
        .map(str::to_owned)
        .collect()
}

/// Waits until `path` holds `lines` lines.
fn wait_lines(path: &Path, lines: usize, child: &mut std::process::Child) -> Vec<String> {
    let deadline = Instant::now() + util::PATIENCE;
    loop {
        let text = std::fs::read_to_string(path).unwrap_or_default();
        if text.lines().count() >= lines {
            return text.lines().map(str::to_owned).collect();
        }
        assert!(child.try_wait().unwrap().is_none(), "the script ended early: {text}");
        assert!(Instant::now() < deadline, "{} has {text:?} after {:?}", path.display(), util::PATIENCE);
        thread::sleep(Duration::from_millis(20));
    }
}

fn wait_exit(child: &mut std::process::Child) -> std::process::ExitStatus {
    let deadline = Instant::now() + util::PATIENCE;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        assert!(Instant::now() < deadline, "the script is still running after {:?}", util::PATIENCE);
        thread::sleep(Duration::from_millis(20));
    }
}

/// Whether a process is gone (or a zombie nobody has reaped yet).
fn gone(pid: &str) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(stat) => stat.rsplit(')').next().is_some_and(|rest| rest.trim_start().starts_with('Z')),
    }
}

fn start_script(scratch: &util::Scratch, workers: usize, finish: bool) -> std::process::Child {
    // A shell cannot trap a signal that was ignored when it started, and a
    // test run from a background job inherits an ignored SIGINT: `env`
    // restores its default, as a terminal's Ctrl-C would find it.
    Command::new("env")
        .arg("--default-signal=INT")
        .arg(script())
        .arg(workers.to_string())
        .env("CURIO_BIN_DIR", fake_bin(scratch))
        .env("CURIO_OUT", scratch.path("out"))
        .env("FAKE_LOG", scratch.path("fake.log"))
        .env("FAKE_FINISH", if finish { "1" } else { "0" })
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start deploy/netns-cluster.sh")
}

#[test]
fn netns_cluster_script_starts_everyone_in_their_namespace_and_cleans_up_on_sigint() {
    let scratch = util::Scratch::new("netns-script-int");
    let mut child = start_script(&scratch, 2, false);
    let pid = child.id();
    let mut started = wait_lines(&scratch.path("fake.log"), 3, &mut child);
    started.sort();
    let base = format!("curio-nc-{pid}");
    let fields: Vec<Vec<&str>> = started.iter().map(|l| l.split(' ').collect()).collect();
    // The learner in host 0, listening on its address; a worker in each other host.
    assert_eq!(fields[0][..2], ["curio", format!("{base}-0").as_str()], "{started:#?}");
    assert!(
        started[0].ends_with("--listen tcp/10.77.0.1:7447 --workers 0 --min-workers 2"),
        "{}",
        started[0]
    );
    for w in 1..=2 {
        assert_eq!(fields[w][..2], ["curio-worker", format!("{base}-{w}").as_str()], "{started:#?}");
        assert!(started[w].contains("--connect tcp/10.77.0.1:7447 --task toy --threads 1"), "{}", started[w]);
    }
    let mut namespaces = script_namespaces(pid);
    namespaces.sort();
    assert_eq!(
        namespaces,
        [format!("{base}-0"), format!("{base}-1"), format!("{base}-2"), format!("{base}-hub")]
    );
    // The workers reach the learner through the bridge.
    let ping = Command::new("ip")
        .args(["netns", "exec", &format!("{base}-2"), "ping", "-c1", "-W2", "-n", "-q", "10.77.0.1"])
        .output()
        .unwrap();
    assert!(
        ping.status.success(),
        "worker 2 cannot reach the learner: {}",
        String::from_utf8_lossy(&ping.stdout)
    );

    assert!(Command::new("kill").args(["-INT", &pid.to_string()]).status().unwrap().success());
    let status = wait_exit(&mut child);
    assert_eq!(status.code(), Some(130), "exit status after SIGINT");
    assert_eq!(script_namespaces(pid), Vec::<String>::new(), "namespaces left after SIGINT");
    for f in &fields {
        assert!(gone(f[2]), "{} (pid {}) still runs", f[0], f[2]);
    }
}

#[test]
fn netns_cluster_script_prints_the_run_directory_and_cleans_up_when_the_run_ends() {
    let scratch = util::Scratch::new("netns-script-end");
    let mut child = start_script(&scratch, 1, true);
    let pid = child.id();
    let status = wait_exit(&mut child);
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    let run_dir = scratch.path("out/toy");
    assert!(stdout.contains(&format!("run directory: {}", run_dir.display())), "{stdout}");
    assert!(run_dir.is_dir());
    assert_eq!(script_namespaces(pid), Vec::<String>::new(), "namespaces left after the run");
    // The worker (which would have slept for a minute) was stopped.
    let log = std::fs::read_to_string(scratch.path("fake.log")).unwrap_or_default();
    for line in log.lines() {
        let pid = line.split(' ').nth(2).unwrap();
        assert!(gone(pid), "still runs: {line}");
    }
}

#[test]
fn netns_cluster_script_refuses_bad_arguments() {
    for args in [&[][..], &["0"], &["x"], &["2", "a.toml", "extra"]] {
        let out = Command::new(script()).args(args).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
        assert!(String::from_utf8_lossy(&out.stderr).contains("usage:"));
    }
}

#[test]
fn zenoh_configs_load_in_zenoh_as_curio_reads_them_and_a_typo_does_not() {
    use curio_proto::net::{NetSettings, check_config};
    let dir = util::root().join("deploy/zenoh");
    for (name, _) in zenoh_configs() {
        let settings = NetSettings { config_file: Some(dir.join(&name)), ..NetSettings::default() };
        check_config(&settings, name.starts_with("learner")).unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    let scratch = util::Scratch::new("zenoh-typo");
    let text =
        std::fs::read_to_string(dir.join("worker.json5")).unwrap().replace("keep_alive", "keep_alive_ms");
    let typo = scratch.path("typo.json5");
    std::fs::write(&typo, text).unwrap();
    let e =
        check_config(&NetSettings { config_file: Some(typo), ..NetSettings::default() }, false).unwrap_err();
    assert!(e.to_string().contains("typo.json5"), "{e}");
}
