//! A one-node Slurm cluster of the test's own: munged with a fresh key,
//! slurmctld and slurmd in the foreground as children of the test, every
//! file (configuration, state, spool, logs, the munge socket) in a scratch
//! directory, ports picked free. Dropped, it stops the daemons and
//! removes the directory. Debian's slurm-wlm 22.05 (`scripts/slurm-env`
//! installs it where it may).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub struct Cluster {
    pub dir: PathBuf,
    pub conf: PathBuf,
    children: Vec<(String, Child)>,
}

use lagnet_tests::on_path as find;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
}

impl Cluster {
    /// Start the cluster, or `None` (having said why) where Slurm is not
    /// installed and this user could not have installed it. Where it could
    /// (root with apt-get, as CI runs), a missing Slurm is a failure: the
    /// README's test command installs it first.
    pub fn start(name: &str) -> Option<Cluster> {
        let need = [
            "munged",
            "slurmctld",
            "slurmd",
            "sbatch",
            "squeue",
            "scancel",
            "scontrol",
            "sinfo",
        ];
        let missing: Vec<&str> = need.iter().copied().filter(|c| find(c).is_none()).collect();
        if !missing.is_empty() {
            if is_root() && find("apt-get").is_some() {
                panic!(
                    "Slurm is not installed ({} missing): scripts/slurm-env installs it (the README's test command runs it first)",
                    missing.join(", ")
                );
            }
            eprintln!(
                "Slurm is not installed ({} missing) and this user cannot install it: skipped",
                missing.join(", ")
            );
            return None;
        }
        let dir = std::env::temp_dir().join(format!("lagnet-slurm-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        for d in ["munge", "sock", "state", "spool", "log"] {
            std::fs::create_dir_all(dir.join(d)).unwrap();
        }
        use std::os::unix::fs::PermissionsExt;
        let perm = |p: &Path, m: u32| {
            std::fs::set_permissions(p, std::fs::Permissions::from_mode(m)).unwrap()
        };
        perm(&dir, 0o755);
        perm(&dir.join("munge"), 0o700);
        perm(&dir.join("sock"), 0o755);
        // a key of our own: nothing outside this cluster can talk to it
        let key = dir.join("munge/munge.key");
        let mut bytes = vec![0u8; 1024];
        std::fs::File::open("/dev/urandom")
            .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut bytes))
            .unwrap();
        std::fs::write(&key, &bytes).unwrap();
        perm(&key, 0o400);
        let socket = dir.join("sock/munge.socket");
        let mut c = Cluster {
            conf: dir.join("slurm.conf"),
            dir: dir.clone(),
            children: Vec::new(),
        };
        c.spawn(
            "munged",
            Command::new(find("munged").unwrap())
                .arg("--foreground")
                .arg("--force")
                .arg(format!("--key-file={}", key.display()))
                .arg(format!("--socket={}", socket.display()))
                .arg(format!(
                    "--pid-file={}",
                    dir.join("munge/munged.pid").display()
                ))
                .arg(format!(
                    "--log-file={}",
                    dir.join("log/munged.log").display()
                ))
                .arg(format!(
                    "--seed-file={}",
                    dir.join("munge/munged.seed").display()
                )),
        );
        wait("munge socket", Duration::from_secs(10), || socket.exists());

        let host = Command::new("hostname")
            .arg("-s")
            .output()
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
            .unwrap();
        // the node as slurmd finds it (CPUs=...)
        let cpus = Command::new(find("slurmd").unwrap())
            .arg("-C")
            .output()
            .ok()
            .and_then(|o| {
                String::from_utf8_lossy(&o.stdout)
                    .split_whitespace()
                    .find_map(|w| w.strip_prefix("CPUs=").and_then(|n| n.parse::<u32>().ok()))
            })
            .unwrap_or(1);
        let d = dir.display();
        let conf = format!(
            "# a one-node cluster of lagnet's sweep test\n\
             ClusterName=lagnettest\n\
             SlurmctldHost={host}(127.0.0.1)\n\
             SlurmctldPort={ctld}\n\
             SlurmdPort={slurmd}\n\
             AuthType=auth/munge\n\
             AuthInfo=socket={sock}\n\
             CredType=cred/munge\n\
             SlurmUser=root\n\
             SlurmdUser=root\n\
             StateSaveLocation={d}/state\n\
             SlurmdSpoolDir={d}/spool\n\
             SlurmctldPidFile={d}/slurmctld.pid\n\
             SlurmdPidFile={d}/slurmd.pid\n\
             SlurmctldLogFile={d}/log/slurmctld.log\n\
             SlurmdLogFile={d}/log/slurmd.log\n\
             ProctrackType=proctrack/linuxproc\n\
             TaskPlugin=task/none\n\
             JobAcctGatherType=jobacct_gather/none\n\
             AccountingStorageType=accounting_storage/none\n\
             JobCompType=jobcomp/none\n\
             SelectType=select/cons_tres\n\
             SelectTypeParameters=CR_CPU\n\
             MpiDefault=none\n\
             ReturnToService=2\n\
             # start batch jobs as they come (default: up to 3 s later)\n\
             SchedulerParameters=batch_sched_delay=0\n\
             NodeName={host} NodeAddr=127.0.0.1 CPUs={cpus} State=UNKNOWN\n\
             PartitionName=lagnet Nodes=ALL Default=YES MaxTime=INFINITE State=UP\n",
            ctld = free_port(),
            slurmd = free_port(),
            sock = socket.display(),
        );
        std::fs::write(&c.conf, conf).unwrap();
        let conf = c.conf.clone();
        c.spawn(
            "slurmctld",
            Command::new(find("slurmctld").unwrap())
                .args(["-D", "-i", "-f"])
                .arg(&conf),
        );
        c.spawn(
            "slurmd",
            Command::new(find("slurmd").unwrap())
                .args(["-D", "-N", &host, "-f"])
                .arg(&conf),
        );
        let sinfo = find("sinfo").unwrap();
        let t0 = Instant::now();
        loop {
            let state = Command::new(&sinfo)
                .env("SLURM_CONF", &conf)
                .args(["-h", "-o", "%T"])
                .output()
                .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
                .unwrap_or_default();
            if state == "idle" {
                break;
            }
            if t0.elapsed() > Duration::from_secs(60) {
                panic!(
                    "the test's Slurm node is not idle after 60 s (sinfo: {state:?}); logs in {}:\n{}",
                    c.dir.display(),
                    c.logs()
                );
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        Some(c)
    }

    fn spawn(&mut self, name: &str, cmd: &mut Command) {
        let log = std::fs::File::create(self.dir.join(format!("log/{name}.stderr"))).unwrap();
        let child = cmd
            .env("SLURM_CONF", self.dir.join("slurm.conf"))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::from(log))
            .spawn()
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        self.children.push((name.to_string(), child));
    }

    /// The daemons' logs, for a failure's message.
    pub fn logs(&self) -> String {
        let mut s = String::new();
        for f in [
            "slurmctld.log",
            "slurmd.log",
            "munged.log",
            "slurmctld.stderr",
            "slurmd.stderr",
        ] {
            let text = std::fs::read_to_string(self.dir.join("log").join(f)).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(15).collect();
            s += &format!("--- {f}\n");
            for l in tail.into_iter().rev() {
                s += l;
                s.push('\n');
            }
        }
        s
    }
}

fn wait(what: &str, timeout: Duration, f: impl Fn() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(
            t0.elapsed() < timeout,
            "{what}: not there after {timeout:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        // slurmd first (it ends its job steps), the controller, then munge
        for (_, c) in self.children.iter_mut().rev() {
            unsafe {
                libc::kill(c.id() as i32, libc::SIGTERM);
            }
        }
        let t0 = Instant::now();
        for (name, c) in self.children.iter_mut().rev() {
            loop {
                match c.try_wait() {
                    Ok(Some(_)) => break,
                    _ if t0.elapsed() > Duration::from_secs(10) => {
                        eprintln!("{name} did not stop on SIGTERM: killed");
                        let _ = c.kill();
                        let _ = c.wait();
                        break;
                    }
                    _ => std::thread::sleep(Duration::from_millis(50)),
                }
            }
        }
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}
