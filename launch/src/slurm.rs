//! `lagnet sweep --engine slurm`: the sweep's points as Slurm job arrays.
//!
//! The sweep writes one shell script (`<out>/slurm/sweep.sbatch`) in which
//! array task `i` of a job submitted with offset `o` runs point `o + i`
//! with exactly the command line the local engine would start, its stderr
//! into `<name>.log` and its exit code into `<name>.exit`. It submits the
//! points with `sbatch --array` (at most [`MAX_ARRAY`] tasks per job, as a
//! cluster's default `MaxArraySize` allows), follows them with `squeue`,
//! and reports each point as its task leaves the queue. Ctrl-C cancels the
//! jobs (`scancel`); the points that finished are kept, so the same
//! command resumes, as a local sweep does.
//!
//! What it assumes of the cluster: `sbatch`, `squeue`, `scancel` and
//! `scontrol` on PATH (the cluster's `slurm.conf` found as those commands
//! find it: `SLURM_CONF` or the default), and the sweep directory, the
//! graph and the lagnet executable at the same paths on the compute nodes
//! (a shared filesystem, as Slurm users' home directories are). sbatch
//! exports the submitting shell's environment to the tasks (its default).
//!
//! Nothing here knows what a point is: a task is a name and a command line.

use std::collections::{BTreeMap, BTreeSet};
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// Tasks per submitted array job: Slurm's default `MaxArraySize` is 1001
/// (indices 0..=1000).
pub const MAX_ARRAY: usize = 1000;

/// How often the queue is asked.
const POLL: Duration = Duration::from_millis(500);

/// How long `squeue` may keep failing (the controller restarting, say)
/// before the sweep gives up on following its jobs (they go on running;
/// the same command picks up what they finished).
const SQUEUE_PATIENCE: Duration = Duration::from_secs(120);

/// One point to run: its name (files `<name>.log`, `<name>.exit` in the
/// sweep directory) and its command line, the program first.
#[derive(Debug, Clone)]
pub struct Task {
    pub name: String,
    pub argv: Vec<OsString>,
}

/// How a task left the queue.
#[derive(Debug, Clone, PartialEq)]
pub enum TaskEnd {
    /// The point's command ran and exited with this code.
    Exited(i32),
    /// The task ended without the command's exit code (cancelled, killed
    /// at its time limit, its node failed): Slurm's state, if it still
    /// knows it, and where its output went.
    Lost(String),
}

/// What is asked of Slurm besides the tasks.
#[derive(Debug, Clone)]
pub struct Options {
    /// At most this many tasks of a job at once (`--array=...%N`).
    pub throttle: Option<usize>,
    /// Points per array task, run one after the other (1: every point
    /// its own task). A scheduler spends about a second on each task it
    /// starts; points that take less are better packed.
    pub per_task: usize,
    /// Passed to sbatch as they are (`--partition=batch`, `--time=10`).
    pub sbatch: Vec<String>,
}

/// A word for `sh`: single-quoted, a quote inside written `'\''`.
pub fn sh_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

fn text_of(s: &OsString) -> Result<String, String> {
    s.to_str()
        .map(str::to_string)
        .ok_or_else(|| format!("{s:?}: not UTF-8, cannot be written into a job script"))
}

/// The job script: array task `$1 + SLURM_ARRAY_TASK_ID` runs line
/// `that` of the script: `per_task` of `tasks` (line j: tasks
/// j*per_task ..), one after the other. It exits with the last non-zero
/// exit code of its points (0 when every one succeeded).
pub fn script(out: &Path, tasks: &[Task], per_task: usize) -> Result<String, String> {
    let dir = text_of(&out.as_os_str().to_os_string())?;
    let mut s = String::from(concat!(
        "#!/bin/sh\n",
        "# Written by `lagnet sweep --engine slurm`: array task i of the job\n",
        "# submitted with offset o (the script's argument) runs the points of\n",
        "# line o + i, each with the command line `--engine local` starts.\n",
    ));
    s += &format!("sweep={}\n", sh_quote(&dir));
    s += concat!(
        "i=$(( $1 + SLURM_ARRAY_TASK_ID ))\n",
        "status=0\n",
        "run() {\n",
        "  name=$1; shift\n",
        "  \"$@\" 2> \"$sweep/$name.log\"\n",
        "  code=$?\n",
        "  echo \"$code\" > \"$sweep/$name.exit\"\n",
        "  [ \"$code\" = 0 ] || status=$code\n",
        "}\n",
        "case \"$i\" in\n",
    );
    for (i, group) in tasks.chunks(per_task.max(1)).enumerate() {
        s += &format!("{i})\n");
        for t in group {
            let words = t
                .argv
                .iter()
                .map(|w| text_of(w).map(|w| sh_quote(&w)))
                .collect::<Result<Vec<_>, _>>()?;
            s += &format!("  run {} {}\n", sh_quote(&t.name), words.join(" "));
        }
        s += "  ;;\n";
    }
    s += concat!(
        "*) echo \"lagnet sweep: no line $i in this script\" >&2; exit 2 ;;\n",
        "esac\n",
        "exit \"$status\"\n",
    );
    Ok(s)
}

/// The `--array` value for `n` tasks.
pub fn array_spec(n: usize, throttle: Option<usize>) -> String {
    let mut a = if n == 1 {
        "0".to_string()
    } else {
        format!("0-{}", n - 1)
    };
    if let Some(t) = throttle {
        a += &format!("%{t}");
    }
    a
}

/// Parse `squeue -h -r -o "%F %K"` lines (array job id, task id) into
/// the set of tasks still queued or running.
pub fn parse_queue(text: &str) -> BTreeSet<(u64, usize)> {
    text.lines()
        .filter_map(|l| {
            let mut w = l.split_whitespace();
            let job = w.next()?.parse().ok()?;
            let task = w.next()?.parse().ok()?;
            Some((job, task))
        })
        .collect()
}

/// The job id sbatch --parsable printed (`id` or `id;cluster`).
pub fn parse_job_id(stdout: &str) -> Option<u64> {
    stdout.trim().split(';').next()?.trim().parse().ok()
}

fn tool(name: &str) -> Command {
    Command::new(name)
}

fn output(mut c: Command, what: &str) -> Result<std::process::Output, String> {
    c.output()
        .map_err(|e| format!("{what}: {e} (is Slurm installed, and its commands on PATH?)"))
}

/// A submitted sweep: its jobs (id, first script line, array tasks) and
/// how many points each array task runs.
pub struct Submitted {
    jobs: Vec<(u64, usize, usize)>,
    per_task: usize,
}

impl Submitted {
    pub fn job_ids(&self) -> Vec<u64> {
        self.jobs.iter().map(|j| j.0).collect()
    }

    /// Cancel every job (`scancel`); errors are reported, not fatal.
    pub fn cancel(&self) {
        let ids: Vec<String> = self.job_ids().iter().map(u64::to_string).collect();
        if ids.is_empty() {
            return;
        }
        match tool("scancel").args(&ids).output() {
            Ok(o) if o.status.success() => {}
            Ok(o) => eprintln!(
                "lagnet sweep: scancel {}: {}",
                ids.join(" "),
                String::from_utf8_lossy(&o.stderr).trim()
            ),
            Err(e) => eprintln!("lagnet sweep: scancel: {e}"),
        }
    }
}

/// Write the script and submit `tasks` as array jobs.
pub fn submit(out: &Path, tasks: &[Task], opt: &Options) -> Result<Submitted, String> {
    let sdir = out.join("slurm");
    std::fs::create_dir_all(&sdir).map_err(|e| format!("{}: {e}", sdir.display()))?;
    let path = sdir.join("sweep.sbatch");
    let per_task = opt.per_task.max(1);
    std::fs::write(&path, script(out, tasks, per_task)?)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    // a result of an earlier attempt must not pass for this one's
    for t in tasks {
        let _ = std::fs::remove_file(out.join(format!("{}.exit", t.name)));
    }
    let cwd = std::env::current_dir().map_err(|e| format!("working directory: {e}"))?;
    let mut sub = Submitted {
        jobs: Vec::new(),
        per_task,
    };
    let lines = tasks.len().div_ceil(per_task);
    for offset in (0..lines).step_by(MAX_ARRAY) {
        let n = MAX_ARRAY.min(lines - offset);
        let mut c = tool("sbatch");
        c.arg("--parsable")
            .arg("--job-name=lagnet-sweep")
            .arg(format!("--array={}", array_spec(n, opt.throttle)))
            .arg(format!("--output={}/%A_%a.out", sdir.display()))
            .arg(format!("--chdir={}", cwd.display()))
            .args(&opt.sbatch)
            .arg(&path)
            .arg(offset.to_string());
        let o = output(c, "sbatch")?;
        let id = o
            .status
            .success()
            .then(|| parse_job_id(&String::from_utf8_lossy(&o.stdout)))
            .flatten();
        let Some(id) = id else {
            sub.cancel();
            return Err(format!(
                "sbatch refused the sweep's job array ({}): {}",
                o.status,
                String::from_utf8_lossy(&o.stderr).trim()
            ));
        };
        sub.jobs.push((id, offset, n));
    }
    Ok(sub)
}

/// What `squeue` says is still queued or running of `sub`'s jobs; `None`
/// when it could not say.
fn queued(sub: &Submitted) -> Result<Option<BTreeSet<(u64, usize)>>, String> {
    let ids: Vec<String> = sub.job_ids().iter().map(u64::to_string).collect();
    let mut c = tool("squeue");
    c.args(["-h", "-r", "-o", "%F %K", "-j", &ids.join(",")]);
    let o = output(c, "squeue")?;
    let err = String::from_utf8_lossy(&o.stderr);
    if o.status.success() {
        return Ok(Some(parse_queue(&String::from_utf8_lossy(&o.stdout))));
    }
    // every job ended and was purged from the controller's memory
    if err.contains("Invalid job id") {
        return Ok(Some(BTreeSet::new()));
    }
    Ok(None)
}

/// Slurm's state of one finished task, if it still knows it.
fn task_state(job: u64, task: usize) -> String {
    tool("scontrol")
        .args(["show", "job", &format!("{job}_{task}")])
        .output()
        .ok()
        .and_then(|o| {
            let text = String::from_utf8_lossy(&o.stdout).into_owned();
            text.split_whitespace()
                .find_map(|w| w.strip_prefix("JobState=").map(str::to_string))
        })
        .unwrap_or_else(|| "unknown to the controller".into())
}

/// The exit code a task's command wrote, if it wrote one.
fn exit_code(out: &Path, name: &str) -> Option<i32> {
    std::fs::read_to_string(out.join(format!("{name}.exit")))
        .ok()?
        .trim()
        .parse()
        .ok()
}

/// Follow `sub` until every array task has left the queue, calling
/// `done(index into tasks, end)` once for each of its points as it does.
/// `stop()` true cancels the jobs and returns an error.
pub fn follow(
    out: &Path,
    tasks: &[Task],
    sub: &Submitted,
    stop: &dyn Fn() -> bool,
    done: &mut dyn FnMut(usize, TaskEnd),
) -> Result<(), String> {
    let mut left: BTreeMap<(u64, usize), usize> = BTreeMap::new();
    for &(job, offset, n) in &sub.jobs {
        for t in 0..n {
            left.insert((job, t), offset + t);
        }
    }
    let points_of = |line: usize| {
        let start = line * sub.per_task;
        start..(start + sub.per_task).min(tasks.len())
    };
    let mut failing_since: Option<Instant> = None;
    while !left.is_empty() {
        let t0 = Instant::now();
        while t0.elapsed() < POLL {
            if stop() {
                sub.cancel();
                return Err(format!(
                    "interrupted: Slurm jobs {} cancelled; the finished points are kept; run the same sweep again to resume",
                    sub.job_ids()
                        .iter()
                        .map(u64::to_string)
                        .collect::<Vec<_>>()
                        .join(", ")
                ));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let Some(q) = queued(sub)? else {
            let since = *failing_since.get_or_insert_with(Instant::now);
            if since.elapsed() > SQUEUE_PATIENCE {
                return Err(format!(
                    "squeue has not answered for {} s: the jobs {:?} may still be running; run the same sweep again to collect what they finish",
                    SQUEUE_PATIENCE.as_secs(),
                    sub.job_ids()
                ));
            }
            continue;
        };
        failing_since = None;
        let ended: Vec<(u64, usize)> = left.keys().filter(|k| !q.contains(k)).copied().collect();
        for k in ended {
            let line = left.remove(&k).expect("listed");
            for i in points_of(line) {
                let end = match exit_code(out, &tasks[i].name) {
                    Some(c) => TaskEnd::Exited(c),
                    None => TaskEnd::Lost(format!(
                        "{}; Slurm's output: {}",
                        task_state(k.0, k.1),
                        task_output(out, k.0, k.1).display()
                    )),
                };
                done(i, end);
            }
        }
    }
    Ok(())
}

/// Where a task's Slurm output goes (`--output`).
pub fn task_output(out: &Path, job: u64, task: usize) -> PathBuf {
    out.join("slurm").join(format!("{job}_{task}.out"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn words_are_quoted_for_sh() {
        assert_eq!(sh_quote("a b"), "'a b'");
        assert_eq!(sh_quote("it's"), r"'it'\''s'");
        assert_eq!(sh_quote("x={p=0.1}"), "'x={p=0.1}'");
    }

    #[test]
    fn the_script_runs_task_offset_plus_index() {
        let tasks = vec![
            Task {
                name: "p-1".into(),
                argv: vec!["/bin/lagnet".into(), "sim".into(), "g.toml".into()],
            },
            Task {
                name: "p-2".into(),
                argv: vec!["/bin/lagnet".into(), "--set".into(), "a='b'".into()],
            },
        ];
        let s = script(Path::new("/s w"), &tasks, 1).unwrap();
        assert!(s.starts_with("#!/bin/sh\n"));
        assert!(s.contains("sweep='/s w'\n"));
        assert!(s.contains("i=$(( $1 + SLURM_ARRAY_TASK_ID ))"));
        assert!(s.contains("0)\n  run 'p-1' '/bin/lagnet' 'sim' 'g.toml'\n  ;;"));
        assert!(s.contains(
            r"1)
  run 'p-2' '/bin/lagnet' '--set' 'a='\''b'\'''
  ;;"
        ));
        assert!(s.contains("*) echo"));
        // two per task: one line runs both
        let s = script(Path::new("/s"), &tasks, 2).unwrap();
        assert!(s.contains("0)\n  run 'p-1'"));
        assert!(s.contains("'g.toml'\n  run 'p-2'"));
        assert!(!s.contains("1)\n"));
    }

    #[test]
    fn the_script_runs_in_sh_as_written() {
        // the script itself, run by sh with a task id, runs that point's
        // command and writes its exit code
        let dir = std::env::temp_dir().join(format!("lagnet-slurm-script-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let tasks = vec![
            Task {
                name: "a".into(),
                argv: vec!["sh".into(), "-c".into(), "echo it\\'s >&2; exit 0".into()],
            },
            Task {
                name: "b".into(),
                argv: vec!["sh".into(), "-c".into(), "exit 3".into()],
            },
        ];
        let path = dir.join("job.sh");
        std::fs::write(&path, script(&dir, &tasks, 1).unwrap()).unwrap();
        for (task, code) in [(0, 0), (1, 3)] {
            let st = Command::new("sh")
                .arg(&path)
                .arg("0")
                .env("SLURM_ARRAY_TASK_ID", task.to_string())
                .status()
                .unwrap();
            assert_eq!(st.code(), Some(code));
        }
        assert_eq!(exit_code(&dir, "a"), Some(0));
        assert_eq!(exit_code(&dir, "b"), Some(3));
        assert_eq!(
            std::fs::read_to_string(dir.join("a.log")).unwrap(),
            "it's\n"
        );
        // offset 1, task 0: the second point
        let _ = std::fs::remove_file(dir.join("b.exit"));
        let st = Command::new("sh")
            .arg(&path)
            .arg("1")
            .env("SLURM_ARRAY_TASK_ID", "0")
            .status()
            .unwrap();
        assert_eq!(st.code(), Some(3));
        assert_eq!(exit_code(&dir, "b"), Some(3));
        // both on one line: both run, the task ends with the failed one's code
        std::fs::write(&path, script(&dir, &tasks, 2).unwrap()).unwrap();
        for n in ["a", "b"] {
            let _ = std::fs::remove_file(dir.join(format!("{n}.exit")));
        }
        let st = Command::new("sh")
            .arg(&path)
            .arg("0")
            .env("SLURM_ARRAY_TASK_ID", "0")
            .status()
            .unwrap();
        assert_eq!(st.code(), Some(3));
        assert_eq!(
            (exit_code(&dir, "a"), exit_code(&dir, "b")),
            (Some(0), Some(3))
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn arrays_queues_and_job_ids_parse() {
        assert_eq!(array_spec(1, None), "0");
        assert_eq!(array_spec(32, None), "0-31");
        assert_eq!(array_spec(32, Some(4)), "0-31%4");
        let q = parse_queue("12 3\n12 4\n13 0\nnot a line\n");
        assert_eq!(q.len(), 3);
        assert!(q.contains(&(12, 3)) && q.contains(&(13, 0)));
        assert_eq!(parse_job_id("42\n"), Some(42));
        assert_eq!(parse_job_id("42;cluster\n"), Some(42));
        assert_eq!(parse_job_id("sbatch: error"), None);
    }
}
