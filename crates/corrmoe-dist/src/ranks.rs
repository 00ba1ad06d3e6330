//! Who is who: the ranks of this node's workers, worked out from launch flags, the torchrun
//! environment or SLURM's, without touching the process environment (the caller passes a lookup
//! closure, so tests are pure).
//!
//! Two shapes come out of it. [`Mode::Spawn`]: this process is a launcher that starts
//! `nproc_per_node` workers (a plain single-node run, or torchrun-style multi-node with
//! `--nnodes/--node-rank/--master-addr`). [`Mode::InProcess`]: something else (torchrun, `srun`
//! with one task per GPU, or our own launcher) already started one process per rank, and this
//! process runs exactly one worker.

use crate::error::DistError;

/// The master address when nothing names one: a single-node run talks over loopback.
pub const DEFAULT_MASTER_ADDR: &str = "127.0.0.1";
/// torchrun's default store port.
pub const DEFAULT_MASTER_PORT: u16 = 29500;

/// The launcher's explicit flags (`--nnodes`, `--node-rank`, `--master-addr`, `--master-port`,
/// `--nproc-per-node`); `None` when not given. They win over every environment variable.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LaunchFlags {
    pub nnodes: Option<usize>,
    pub node_rank: Option<usize>,
    pub master_addr: Option<String>,
    pub master_port: Option<u16>,
    pub nproc_per_node: Option<usize>,
}

/// Whether this process starts the workers or is one.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Spawn one worker per entry of [`LaunchPlan::workers`] and supervise them.
    Spawn,
    /// Run the single worker of [`LaunchPlan::workers`] in this process.
    InProcess,
}

/// What decided the plan (for the log line that says how the run was started).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    /// `--nnodes`, `--node-rank` or `--nproc-per-node` was given.
    Flags,
    /// `RANK`/`WORLD_SIZE` (torchrun, or our own launcher's workers).
    Torchrun,
    /// `SLURM_PROCID`/`SLURM_NTASKS` (`srun`).
    Slurm,
    /// Nothing: a single-node run with the caller's default worker count.
    Default,
}

impl std::fmt::Display for Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Source::Flags => "the command line",
            Source::Torchrun => "RANK/WORLD_SIZE (torchrun)",
            Source::Slurm => "SLURM_PROCID/SLURM_NTASKS (srun)",
            Source::Default => "the default",
        })
    }
}

/// One worker's place in the world.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WorkerRank {
    /// Global rank, `0..world_size`.
    pub rank: usize,
    /// Rank on this node; also the index of the GPU the worker uses.
    pub local_rank: usize,
    pub world_size: usize,
}

/// The resolved launch: the node, the master (rank 0's store) and this node's workers.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LaunchPlan {
    pub mode: Mode,
    pub source: Source,
    pub nnodes: usize,
    pub node_rank: usize,
    pub nproc_per_node: usize,
    pub world_size: usize,
    pub master_addr: String,
    pub master_port: u16,
    /// The workers this process runs or spawns, by local rank.
    pub workers: Vec<WorkerRank>,
}

impl LaunchPlan {
    /// `host:port` of the store, with brackets around an IPv6 literal.
    pub fn master(&self) -> String {
        endpoint(&self.master_addr, self.master_port)
    }

    /// The environment a spawned worker needs so that its own [`plan_launch`] finds exactly
    /// `worker` (torchrun's names, so the same binary also runs under torchrun).
    pub fn worker_env(&self, worker: &WorkerRank) -> Vec<(&'static str, String)> {
        vec![
            ("RANK", worker.rank.to_string()),
            ("LOCAL_RANK", worker.local_rank.to_string()),
            ("WORLD_SIZE", worker.world_size.to_string()),
            ("LOCAL_WORLD_SIZE", self.nproc_per_node.to_string()),
            ("GROUP_RANK", self.node_rank.to_string()),
            ("GROUP_WORLD_SIZE", self.nnodes.to_string()),
            ("MASTER_ADDR", self.master_addr.clone()),
            ("MASTER_PORT", self.master_port.to_string()),
        ]
    }
}

/// `host:port`, bracketing a bare IPv6 address.
pub(crate) fn endpoint(host: &str, port: u16) -> String {
    if host.contains(':') && !host.starts_with('[') {
        format!("[{host}]:{port}")
    } else {
        format!("{host}:{port}")
    }
}

/// Resolves the launch plan. Precedence: explicit flags, then torchrun's variables, then SLURM's,
/// then defaults (`127.0.0.1:29500`, `default_nproc` workers: the number of visible GPUs, or 1 on
/// CPU).
///
/// Any of `--nnodes/--node-rank/--nproc-per-node` makes this process a launcher ([`Mode::Spawn`]);
/// under `srun` with one task per node (`SLURM_NTASKS == SLURM_NNODES`) the node count and rank
/// then come from SLURM. Without those flags, `RANK` (torchrun) or else `SLURM_PROCID` (`srun`
/// with one task per GPU) makes this process one worker ([`Mode::InProcess`]). The master is
/// `--master-addr`, else `MASTER_ADDR`, else (multi-node SLURM) the first host of
/// `SLURM_JOB_NODELIST`; the port is `--master-port`, else `MASTER_PORT`, else under SLURM a port
/// derived from `SLURM_JOB_ID` (so two jobs sharing a node don't collide), else 29500.
pub fn plan_launch(
    flags: &LaunchFlags,
    env: impl Fn(&str) -> Option<String>,
    default_nproc: usize,
) -> Result<LaunchPlan, DistError> {
    let env = Env(&env);
    check_flags(flags)?;
    let spawn_flags =
        flags.nnodes.is_some() || flags.node_rank.is_some() || flags.nproc_per_node.is_some();
    if !spawn_flags {
        if env.get("RANK").is_some() || env.get("WORLD_SIZE").is_some() {
            return torchrun_worker(flags, &env);
        }
        if env.get("SLURM_PROCID").is_some() {
            return slurm_worker(flags, &env);
        }
    }
    spawn_plan(flags, &env, default_nproc.max(1), spawn_flags)
}

fn check_flags(flags: &LaunchFlags) -> Result<(), DistError> {
    let bad = |flag, value: String, reason: &str| DistError::Flag {
        flag,
        value,
        reason: reason.into(),
    };
    if flags.nnodes == Some(0) {
        return Err(bad("nnodes", "0".into(), "must be at least 1"));
    }
    if flags.nproc_per_node == Some(0) {
        return Err(bad("nproc-per-node", "0".into(), "must be at least 1"));
    }
    if flags.master_port == Some(0) {
        return Err(bad(
            "master-port",
            "0".into(),
            "must be a fixed port (1-65535) every node can name",
        ));
    }
    if let Some(addr) = &flags.master_addr
        && addr.trim().is_empty()
    {
        return Err(bad("master-addr", format!("{addr:?}"), "is empty"));
    }
    Ok(())
}

/// This process is one torchrun-style worker.
fn torchrun_worker(flags: &LaunchFlags, env: &Env) -> Result<LaunchPlan, DistError> {
    let rank = env.required("RANK", "WORLD_SIZE is set")?;
    let world_size = env.required("WORLD_SIZE", "RANK is set")?;
    if world_size == 0 {
        return Err(env.invalid("WORLD_SIZE", "must be at least 1"));
    }
    if rank >= world_size {
        return Err(env.invalid("RANK", &format!("must be below WORLD_SIZE={world_size}")));
    }
    let local_rank = match env.usize("LOCAL_RANK")? {
        Some(l) => l,
        None if world_size == 1 => 0,
        None => {
            return Err(DistError::Env {
                var: "LOCAL_RANK".into(),
                value: String::new(),
                reason: format!(
                    "is not set but RANK={rank} of WORLD_SIZE={world_size} is; set LOCAL_RANK to \
                     the worker's GPU index on its node"
                ),
            });
        }
    };
    let nproc_per_node = env.usize("LOCAL_WORLD_SIZE")?.unwrap_or(world_size).max(1);
    if local_rank >= nproc_per_node {
        return Err(env.invalid(
            "LOCAL_RANK",
            &format!("must be below LOCAL_WORLD_SIZE={nproc_per_node}"),
        ));
    }
    let node_rank = env.usize("GROUP_RANK")?.unwrap_or(rank / nproc_per_node);
    let nnodes = env
        .usize("GROUP_WORLD_SIZE")?
        .unwrap_or(world_size.div_ceil(nproc_per_node))
        .max(1);
    let master_addr = flags
        .master_addr
        .clone()
        .or_else(|| env.get("MASTER_ADDR"))
        .unwrap_or_else(|| DEFAULT_MASTER_ADDR.into());
    let master_port = match flags.master_port {
        Some(p) => p,
        // torchrun's agent serves its own store on MASTER_PORT; ours goes on the next port.
        None if env.get("TORCHELASTIC_USE_AGENT_STORE").as_deref() == Some("True") => env
            .port("MASTER_PORT")?
            .unwrap_or(DEFAULT_MASTER_PORT)
            .checked_add(1)
            .ok_or_else(|| {
                env.invalid(
                    "MASTER_PORT",
                    "is torchrun's store; corrmoe's goes on MASTER_PORT + 1, which must exist",
                )
            })?,
        None => env.port("MASTER_PORT")?.unwrap_or(DEFAULT_MASTER_PORT),
    };
    Ok(LaunchPlan {
        mode: Mode::InProcess,
        source: Source::Torchrun,
        nnodes,
        node_rank,
        nproc_per_node,
        world_size,
        master_addr,
        master_port,
        workers: vec![WorkerRank {
            rank,
            local_rank,
            world_size,
        }],
    })
}

/// This process is one `srun` task (one task per GPU).
fn slurm_worker(flags: &LaunchFlags, env: &Env) -> Result<LaunchPlan, DistError> {
    let rank = env.required("SLURM_PROCID", "this is a SLURM task")?;
    let world_size = env.required("SLURM_NTASKS", "SLURM_PROCID is set")?;
    if world_size == 0 {
        return Err(env.invalid("SLURM_NTASKS", "must be at least 1"));
    }
    if rank >= world_size {
        return Err(env.invalid(
            "SLURM_PROCID",
            &format!("must be below SLURM_NTASKS={world_size}"),
        ));
    }
    let local_rank = env.usize("SLURM_LOCALID")?.unwrap_or(0);
    let nnodes = slurm_nnodes(env)?.unwrap_or(1).max(1);
    let node_rank = env.usize("SLURM_NODEID")?.unwrap_or(0);
    if node_rank >= nnodes {
        return Err(env.invalid(
            "SLURM_NODEID",
            &format!("must be below the node count {nnodes}"),
        ));
    }
    let nproc_per_node = world_size.div_ceil(nnodes);
    let (master_addr, master_port) = master_from(flags, env, nnodes, true)?;
    Ok(LaunchPlan {
        mode: Mode::InProcess,
        source: Source::Slurm,
        nnodes,
        node_rank,
        nproc_per_node,
        world_size,
        master_addr,
        master_port,
        workers: vec![WorkerRank {
            rank,
            local_rank,
            world_size,
        }],
    })
}

/// This process is a launcher for `nproc_per_node` workers.
fn spawn_plan(
    flags: &LaunchFlags,
    env: &Env,
    default_nproc: usize,
    from_flags: bool,
) -> Result<LaunchPlan, DistError> {
    // Under `srun --ntasks-per-node=1 corrmoe-launch --nproc-per-node N`, SLURM knows the nodes.
    let slurm_per_node = match (env.usize("SLURM_NTASKS")?, slurm_nnodes(env)?) {
        (Some(tasks), Some(nodes)) => env.get("SLURM_PROCID").is_some() && tasks == nodes,
        _ => false,
    };
    let nnodes = match flags.nnodes {
        Some(n) => n,
        None if slurm_per_node => slurm_nnodes(env)?.unwrap_or(1).max(1),
        None => 1,
    };
    let node_rank = match flags.node_rank {
        Some(r) => r,
        None if slurm_per_node => env.usize("SLURM_NODEID")?.unwrap_or(0),
        None => 0,
    };
    if node_rank >= nnodes {
        return Err(DistError::Flag {
            flag: "node-rank",
            value: node_rank.to_string(),
            reason: format!("must be below --nnodes {nnodes}"),
        });
    }
    let nproc_per_node = flags.nproc_per_node.unwrap_or(default_nproc);
    let world_size = nnodes * nproc_per_node;
    let (master_addr, master_port) = master_from(flags, env, nnodes, slurm_per_node)?;
    let workers = (0..nproc_per_node)
        .map(|local_rank| WorkerRank {
            rank: node_rank * nproc_per_node + local_rank,
            local_rank,
            world_size,
        })
        .collect();
    Ok(LaunchPlan {
        mode: Mode::Spawn,
        source: if from_flags {
            Source::Flags
        } else {
            Source::Default
        },
        nnodes,
        node_rank,
        nproc_per_node,
        world_size,
        master_addr,
        master_port,
        workers,
    })
}

fn slurm_nnodes(env: &Env) -> Result<Option<usize>, DistError> {
    match env.usize("SLURM_NNODES")? {
        Some(n) => Ok(Some(n)),
        None => env.usize("SLURM_JOB_NUM_NODES"),
    }
}

/// The master address and port, by the precedence documented on [`plan_launch`].
fn master_from(
    flags: &LaunchFlags,
    env: &Env,
    nnodes: usize,
    slurm: bool,
) -> Result<(String, u16), DistError> {
    let addr = match (&flags.master_addr, env.get("MASTER_ADDR")) {
        (Some(a), _) => a.clone(),
        (None, Some(a)) => a,
        (None, None) if slurm && nnodes > 1 => {
            slurm_first_host(env)?.unwrap_or_else(|| DEFAULT_MASTER_ADDR.into())
        }
        (None, None) => DEFAULT_MASTER_ADDR.into(),
    };
    let port = match flags.master_port {
        Some(p) => p,
        None => match env.port("MASTER_PORT")? {
            Some(p) => p,
            None if slurm => match env.usize("SLURM_JOB_ID")? {
                Some(id) => slurm_port(id),
                None => DEFAULT_MASTER_PORT,
            },
            None => DEFAULT_MASTER_PORT,
        },
    };
    Ok((addr, port))
}

/// A port in 15000..35000 fixed by the job id, the same on every node of the job.
fn slurm_port(job_id: usize) -> u16 {
    15000 + (job_id % 20000) as u16
}

fn slurm_first_host(env: &Env) -> Result<Option<String>, DistError> {
    for var in ["SLURM_JOB_NODELIST", "SLURM_NODELIST"] {
        if let Some(list) = env.get(var) {
            let hosts = expand_nodelist(&list).map_err(|reason| DistError::Env {
                var: var.into(),
                value: list.clone(),
                reason,
            })?;
            return Ok(hosts.into_iter().next());
        }
    }
    Ok(None)
}

/// Expands SLURM's compressed host list: `gpu[01-04,07],cpu3` is `gpu01 gpu02 gpu03 gpu04 gpu07
/// cpu3`. Zero padding is kept; several bracket groups in one name (`r[1-2]-n[1-2]`) multiply.
pub fn expand_nodelist(list: &str) -> Result<Vec<String>, String> {
    let mut hosts = Vec::new();
    for item in split_top_level(list)? {
        let item = item.trim();
        if item.is_empty() {
            continue;
        }
        let mut names = vec![String::new()];
        let mut rest = item;
        while !rest.is_empty() {
            match rest.find('[') {
                None => {
                    names.iter_mut().for_each(|n| n.push_str(rest));
                    rest = "";
                }
                Some(open) => {
                    let literal = &rest[..open];
                    let close = rest[open..]
                        .find(']')
                        .map(|c| open + c)
                        .ok_or_else(|| format!("{item:?} has an unclosed '['"))?;
                    let values = expand_ranges(&rest[open + 1..close])
                        .map_err(|e| format!("{item:?}: {e}"))?;
                    names = names
                        .iter()
                        .flat_map(|n| values.iter().map(move |v| format!("{n}{literal}{v}")))
                        .collect();
                    rest = &rest[close + 1..];
                }
            }
        }
        if names.iter().any(|n| n.contains(']')) {
            return Err(format!("{item:?} has a ']' without '['"));
        }
        hosts.extend(names);
    }
    if hosts.is_empty() {
        return Err("names no host".into());
    }
    Ok(hosts)
}

/// Splits at commas outside brackets.
fn split_top_level(list: &str) -> Result<Vec<&str>, String> {
    let mut parts = Vec::new();
    let (mut depth, mut start) = (0i32, 0);
    for (i, c) in list.char_indices() {
        match c {
            '[' => depth += 1,
            ']' => {
                depth -= 1;
                if depth < 0 {
                    return Err("has a ']' without '['".into());
                }
            }
            ',' if depth == 0 => {
                parts.push(&list[start..i]);
                start = i + 1;
            }
            _ => {}
        }
        if depth > 1 {
            return Err("has nested brackets".into());
        }
    }
    if depth != 0 {
        return Err("has an unclosed '['".into());
    }
    parts.push(&list[start..]);
    Ok(parts)
}

/// `01-04,07` into `01 02 03 04 07`, padded to the width of each range's first number.
fn expand_ranges(spec: &str) -> Result<Vec<String>, String> {
    let mut out = Vec::new();
    for part in spec.split(',') {
        let part = part.trim();
        let (lo, hi) = part.split_once('-').unwrap_or((part, part));
        let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
        if !digits(lo) || !digits(hi) {
            return Err(format!("{part:?} is not a number or a range of numbers"));
        }
        let width = lo.len();
        let (a, b): (u64, u64) = (
            lo.parse().map_err(|_| format!("{lo:?} is too large"))?,
            hi.parse().map_err(|_| format!("{hi:?} is too large"))?,
        );
        if a > b {
            return Err(format!("range {part:?} runs backwards"));
        }
        out.extend((a..=b).map(|v| format!("{v:0width$}")));
    }
    Ok(out)
}

/// The lookup closure, with parsing that names the variable on failure. Empty values count as
/// unset (scripts often `export VAR=`).
struct Env<'a>(&'a dyn Fn(&str) -> Option<String>);

impl Env<'_> {
    fn get(&self, var: &str) -> Option<String> {
        (self.0)(var)
            .map(|v| v.trim().to_string())
            .filter(|v| !v.is_empty())
    }

    fn usize(&self, var: &str) -> Result<Option<usize>, DistError> {
        self.get(var)
            .map(|v| {
                v.parse::<usize>().map_err(|_| DistError::Env {
                    var: var.into(),
                    value: v.clone(),
                    reason: "is not a non-negative integer".into(),
                })
            })
            .transpose()
    }

    fn port(&self, var: &str) -> Result<Option<u16>, DistError> {
        self.get(var)
            .map(|v| match v.parse::<u16>() {
                Ok(p) if p > 0 => Ok(p),
                _ => Err(DistError::Env {
                    var: var.into(),
                    value: v.clone(),
                    reason: "is not a port (1-65535)".into(),
                }),
            })
            .transpose()
    }

    fn required(&self, var: &str, because: &str) -> Result<usize, DistError> {
        self.usize(var)?.ok_or_else(|| DistError::Env {
            var: var.into(),
            value: String::new(),
            reason: format!("is not set, but {because}"),
        })
    }

    fn invalid(&self, var: &str, reason: &str) -> DistError {
        DistError::Env {
            var: var.into(),
            value: self.get(var).unwrap_or_default(),
            reason: reason.into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn env(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> + use<> {
        let map: HashMap<String, String> = pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        move |k| map.get(k).cloned()
    }

    #[test]
    fn defaults_spawn_one_node_on_loopback() {
        let plan = plan_launch(&LaunchFlags::default(), env(&[]), 2).unwrap();
        assert_eq!(plan.mode, Mode::Spawn);
        assert_eq!(plan.source, Source::Default);
        assert_eq!((plan.nnodes, plan.node_rank, plan.world_size), (1, 0, 2));
        assert_eq!(plan.master(), "127.0.0.1:29500");
        let ranks: Vec<_> = plan
            .workers
            .iter()
            .map(|w| (w.rank, w.local_rank))
            .collect();
        assert_eq!(ranks, vec![(0, 0), (1, 1)]);
        // No GPU: the caller passes 0 or 1; still one worker.
        let cpu = plan_launch(&LaunchFlags::default(), env(&[]), 0).unwrap();
        assert_eq!(cpu.workers.len(), 1);
    }

    #[test]
    fn flags_give_a_multi_node_spawn_plan() {
        let flags = LaunchFlags {
            nnodes: Some(2),
            node_rank: Some(1),
            master_addr: Some("node0".into()),
            master_port: Some(1234),
            nproc_per_node: Some(4),
        };
        let plan = plan_launch(&flags, env(&[]), 8).unwrap();
        assert_eq!((plan.mode, plan.source), (Mode::Spawn, Source::Flags));
        assert_eq!(plan.world_size, 8);
        assert_eq!(plan.master(), "node0:1234");
        let ranks: Vec<_> = plan.workers.iter().map(|w| w.rank).collect();
        assert_eq!(ranks, vec![4, 5, 6, 7]);
        assert!(plan.workers.iter().all(|w| w.world_size == 8));
    }

    #[test]
    fn under_torchrun_the_store_takes_the_port_after_the_agent_s() {
        let vars = [
            ("RANK", "1"),
            ("WORLD_SIZE", "2"),
            ("LOCAL_RANK", "1"),
            ("MASTER_ADDR", "localhost"),
            ("MASTER_PORT", "39139"),
        ];
        let plan = plan_launch(&LaunchFlags::default(), env(&vars), 1).unwrap();
        assert_eq!(plan.master(), "localhost:39139");
        let mut agent = vars.to_vec();
        agent.push(("TORCHELASTIC_USE_AGENT_STORE", "True"));
        let plan = plan_launch(&LaunchFlags::default(), env(&agent), 1).unwrap();
        assert_eq!(plan.master(), "localhost:39140");
        agent[4] = ("MASTER_PORT", "65535");
        let err = plan_launch(&LaunchFlags::default(), env(&agent), 1).unwrap_err();
        assert!(
            err.to_string().starts_with("MASTER_PORT=\"65535\""),
            "{err}"
        );
    }

    #[test]
    fn flags_win_over_torchrun_and_slurm() {
        let e = env(&[
            ("RANK", "3"),
            ("WORLD_SIZE", "4"),
            ("LOCAL_RANK", "3"),
            ("MASTER_ADDR", "10.0.0.9"),
            ("MASTER_PORT", "4000"),
            ("SLURM_PROCID", "1"),
            ("SLURM_NTASKS", "2"),
        ]);
        let flags = LaunchFlags {
            nproc_per_node: Some(2),
            master_port: Some(5000),
            ..Default::default()
        };
        let plan = plan_launch(&flags, &e, 8).unwrap();
        assert_eq!(
            (plan.mode, plan.world_size, plan.workers.len()),
            (Mode::Spawn, 2, 2)
        );
        // The address flag is absent, so MASTER_ADDR still fills it; the port flag wins.
        assert_eq!(plan.master(), "10.0.0.9:5000");
    }

    #[test]
    fn torchrun_env_makes_one_in_process_worker_and_wins_over_slurm() {
        let e = env(&[
            ("RANK", "5"),
            ("WORLD_SIZE", "8"),
            ("LOCAL_RANK", "1"),
            ("LOCAL_WORLD_SIZE", "4"),
            ("MASTER_ADDR", "host-a"),
            ("MASTER_PORT", "29600"),
            ("SLURM_PROCID", "0"),
            ("SLURM_NTASKS", "2"),
        ]);
        let plan = plan_launch(&LaunchFlags::default(), e, 1).unwrap();
        assert_eq!(
            (plan.mode, plan.source),
            (Mode::InProcess, Source::Torchrun)
        );
        assert_eq!(
            plan.workers,
            vec![WorkerRank {
                rank: 5,
                local_rank: 1,
                world_size: 8
            }]
        );
        assert_eq!(
            (plan.nnodes, plan.node_rank, plan.nproc_per_node),
            (2, 1, 4)
        );
        assert_eq!(plan.master(), "host-a:29600");
    }

    #[test]
    fn torchrun_env_errors_name_the_variable() {
        let e = env(&[("RANK", "2"), ("WORLD_SIZE", "2"), ("LOCAL_RANK", "0")]);
        let err = plan_launch(&LaunchFlags::default(), e, 1).unwrap_err();
        assert!(err.to_string().contains("RANK=\"2\""), "{err}");
        let e = env(&[("RANK", "0")]);
        let err = plan_launch(&LaunchFlags::default(), e, 1).unwrap_err();
        assert!(err.to_string().starts_with("WORLD_SIZE="), "{err}");
        let e = env(&[("RANK", "1"), ("WORLD_SIZE", "2")]);
        let err = plan_launch(&LaunchFlags::default(), e, 1).unwrap_err();
        assert!(err.to_string().starts_with("LOCAL_RANK="), "{err}");
        let e = env(&[("RANK", "x"), ("WORLD_SIZE", "2")]);
        let err = plan_launch(&LaunchFlags::default(), e, 1).unwrap_err();
        assert!(
            err.to_string().contains("not a non-negative integer"),
            "{err}"
        );
        let e = env(&[("RANK", "0"), ("WORLD_SIZE", "1"), ("MASTER_PORT", "99999")]);
        let err = plan_launch(&LaunchFlags::default(), e, 1).unwrap_err();
        assert!(err.to_string().starts_with("MASTER_PORT="), "{err}");
    }

    #[test]
    fn slurm_env_makes_one_in_process_worker_with_the_first_host_as_master() {
        let e = env(&[
            ("SLURM_PROCID", "6"),
            ("SLURM_NTASKS", "8"),
            ("SLURM_LOCALID", "2"),
            ("SLURM_NODEID", "1"),
            ("SLURM_NNODES", "2"),
            ("SLURM_JOB_NODELIST", "gpu[07-08],cpu3"),
            ("SLURM_JOB_ID", "123456"),
        ]);
        let plan = plan_launch(&LaunchFlags::default(), e, 4).unwrap();
        assert_eq!((plan.mode, plan.source), (Mode::InProcess, Source::Slurm));
        assert_eq!(
            plan.workers,
            vec![WorkerRank {
                rank: 6,
                local_rank: 2,
                world_size: 8
            }]
        );
        assert_eq!(
            (plan.nnodes, plan.node_rank, plan.nproc_per_node),
            (2, 1, 4)
        );
        assert_eq!(plan.master_addr, "gpu07");
        assert_eq!(plan.master_port, 15000 + (123456 % 20000) as u16);
    }

    #[test]
    fn slurm_single_node_uses_loopback_and_master_env_wins() {
        let e = env(&[
            ("SLURM_PROCID", "1"),
            ("SLURM_NTASKS", "2"),
            ("SLURM_LOCALID", "1"),
            ("SLURM_NNODES", "1"),
            ("SLURM_JOB_NODELIST", "gpu01"),
        ]);
        let plan = plan_launch(&LaunchFlags::default(), e, 2).unwrap();
        assert_eq!(plan.master(), "127.0.0.1:29500");
        let e = env(&[
            ("SLURM_PROCID", "1"),
            ("SLURM_NTASKS", "2"),
            ("SLURM_NNODES", "2"),
            ("SLURM_NODEID", "1"),
            ("SLURM_JOB_NODELIST", "gpu[01-02]"),
            ("MASTER_ADDR", "10.1.1.1"),
            ("MASTER_PORT", "7000"),
        ]);
        let plan = plan_launch(&LaunchFlags::default(), e, 2).unwrap();
        assert_eq!(plan.master(), "10.1.1.1:7000");
    }

    #[test]
    fn srun_one_task_per_node_with_nproc_flag_spawns_from_slurm_nodes() {
        let e = env(&[
            ("SLURM_PROCID", "1"),
            ("SLURM_NTASKS", "2"),
            ("SLURM_NNODES", "2"),
            ("SLURM_NODEID", "1"),
            ("SLURM_JOB_NODELIST", "node[3,5]"),
            ("SLURM_JOB_ID", "42"),
        ]);
        let flags = LaunchFlags {
            nproc_per_node: Some(4),
            ..Default::default()
        };
        let plan = plan_launch(&flags, e, 1).unwrap();
        assert_eq!(plan.mode, Mode::Spawn);
        assert_eq!((plan.nnodes, plan.node_rank, plan.world_size), (2, 1, 8));
        assert_eq!(plan.workers[0].rank, 4);
        assert_eq!(plan.master(), "node3:15042");
    }

    #[test]
    fn worker_env_round_trips_into_the_workers_own_plan() {
        let flags = LaunchFlags {
            nnodes: Some(2),
            node_rank: Some(1),
            master_addr: Some("fe80::1".into()),
            master_port: Some(4242),
            nproc_per_node: Some(3),
        };
        let plan = plan_launch(&flags, env(&[]), 1).unwrap();
        assert_eq!(plan.master(), "[fe80::1]:4242");
        for w in &plan.workers {
            let vars: Vec<(String, String)> = plan
                .worker_env(w)
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect();
            let pairs: Vec<(&str, &str)> =
                vars.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
            let seen = plan_launch(&LaunchFlags::default(), env(&pairs), 1).unwrap();
            assert_eq!(seen.mode, Mode::InProcess);
            assert_eq!(seen.workers, vec![*w]);
            assert_eq!((seen.nnodes, seen.node_rank), (2, 1));
            assert_eq!(seen.master(), plan.master());
        }
    }

    #[test]
    fn bad_flags_are_named() {
        let flags = LaunchFlags {
            nnodes: Some(2),
            node_rank: Some(2),
            ..Default::default()
        };
        let err = plan_launch(&flags, env(&[]), 1).unwrap_err();
        assert!(err.to_string().starts_with("--node-rank 2"), "{err}");
        let flags = LaunchFlags {
            nproc_per_node: Some(0),
            ..Default::default()
        };
        let err = plan_launch(&flags, env(&[]), 1).unwrap_err();
        assert!(err.to_string().starts_with("--nproc-per-node 0"), "{err}");
    }

    #[test]
    fn nodelists_expand() {
        assert_eq!(
            expand_nodelist("gpu[01-04,07],cpu3").unwrap(),
            ["gpu01", "gpu02", "gpu03", "gpu04", "gpu07", "cpu3"]
        );
        assert_eq!(expand_nodelist("node1").unwrap(), ["node1"]);
        assert_eq!(expand_nodelist("n[8-10]").unwrap(), ["n8", "n9", "n10"]);
        assert_eq!(
            expand_nodelist("r[1-2]-n[1,3]x").unwrap(),
            ["r1-n1x", "r1-n3x", "r2-n1x", "r2-n3x"]
        );
        assert_eq!(
            expand_nodelist("a,b[0009-0010]").unwrap(),
            ["a", "b0009", "b0010"]
        );
        for bad in ["gpu[01-", "gpu]1", "gpu[a-b]", "gpu[4-2]", "", "x[[1]]"] {
            assert!(expand_nodelist(bad).is_err(), "{bad:?} should not parse");
        }
        let e = env(&[
            ("SLURM_PROCID", "0"),
            ("SLURM_NTASKS", "2"),
            ("SLURM_NNODES", "2"),
            ("SLURM_JOB_NODELIST", "gpu[01-"),
        ]);
        let err = plan_launch(&LaunchFlags::default(), e, 1).unwrap_err();
        assert!(err.to_string().starts_with("SLURM_JOB_NODELIST="), "{err}");
    }
}
