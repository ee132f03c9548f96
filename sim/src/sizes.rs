//! Sizes and memory: the caps on a scene, the scene file's size limit, and the up-front
//! estimate of the bytes a scene will need, checked against the machine's memory before
//! anything big is allocated.
//!
//! Every buffer of a scene is also allocated fallibly (`try_reserve`), but on Linux that
//! only fails for sizes beyond the address space: with overcommit, an allocation larger than
//! the RAM succeeds and the process is killed (or aborts) later, when the pages are touched.
//! So before building, [`estimate_bytes`] adds up what the particles, the springs, the matrix
//! blocks and the solver (multigrid levels, Cholesky pattern) will take, and [`check_memory`]
//! refuses a scene whose estimate exceeds the memory the machine has available
//! (`MemAvailable` in /proc/meminfo, or the `KEEL_MEMORY_LIMIT` environment variable in
//! bytes). Where neither can be read there is no up-front check. See docs/scenes.md.

use std::io::Read;
use std::path::Path;

/// Most particles a scene may have (listed plus cloth).
pub const MAX_PARTICLES: usize = 4_000_000;

/// Most springs a scene may have (listed plus cloth; a 4-million-particle cloth has about
/// 24 million).
pub const MAX_SPRINGS: usize = 32_000_000;

/// Largest scene file read, in bytes (64 MiB).
pub const MAX_SCENE_FILE_BYTES: u64 = 64 << 20;

/// The environment variable that, when set to a number of bytes, replaces `MemAvailable` as
/// the memory a scene may use.
pub const MEMORY_LIMIT_VAR: &str = "KEEL_MEMORY_LIMIT";

/// The springs of an nx x ny cloth (structural, shear, bend), or None if the count overflows.
pub fn cloth_spring_count(nx: usize, ny: usize) -> Option<usize> {
    let structural = nx
        .checked_sub(1)?
        .checked_mul(ny)?
        .checked_add(nx.checked_mul(ny.checked_sub(1)?)?)?;
    let shear = 2usize.checked_mul(nx.checked_sub(1)?.checked_mul(ny.checked_sub(1)?)?)?;
    let bend = nx
        .saturating_sub(2)
        .checked_mul(ny)?
        .checked_add(nx.checked_mul(ny.saturating_sub(2))?)?;
    structural.checked_add(shear)?.checked_add(bend)
}

/// What a scene's size comes to, for the up-front memory check.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SizeEstimate {
    pub particles: usize,
    pub springs: usize,
    /// 3x3 blocks of the system matrix (an upper bound: n plus two per spring).
    pub blocks: u64,
    /// Estimated bytes of everything the simulation allocates.
    pub bytes: u64,
}

/// Bytes per particle: the state and its two copies, the integrator's 22 vectors, PCG's four
/// vectors and inverse diagonal blocks, and the per-particle bookkeeping.
const PARTICLE_BYTES: u64 = 1024;
/// Bytes per spring: the spring, its matrix slots and its pair's claim, its coupling and the
/// build's sort entries.
const SPRING_BYTES: u64 = 120;
/// Bytes per matrix block (a slot of the CSR): its column and its block index.
const BLOCK_BYTES: u64 = 8;
/// Bytes per stored 3x3 block (six symmetric values): one per particle and one per coupled
/// pair (matrix.rs).
const STORED_BLOCK_BYTES: u64 = 48;
/// Bytes per block and per node of one multigrid level in f64 (the worst precision), with
/// its transfer plan; the coarse levels together are counted as one more level 0.
const MG_BLOCK_BYTES: u64 = 112;
const MG_NODE_BYTES: u64 = 320;
/// Cholesky: per matrix block, the scalar pattern (index and value) of its lower half and the
/// block -> value map; the factor's fill-in counted as 8 times the pattern (its exact size is
/// checked again after the symbolic analysis, before it is allocated).
const CHOLESKY_BLOCK_BYTES: u64 = 9 * 4 + 5 * 16 + 8 * 5 * 8;

/// The solver's share of the estimate: what it keeps beyond the matrix. Its own type, not
/// the scene's solver settings, so that this file (which the scene's stages use for their
/// caps) depends on nothing of the scene's: `scene/build.rs` maps the settings onto it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SolverMemory {
    /// PCG with a preconditioner that keeps nothing of its own (Jacobi, block-Jacobi, none).
    Pcg,
    /// PCG with the multigrid hierarchy.
    Multigrid,
    /// The sparse Cholesky factor.
    Cholesky,
}

/// The estimate for a scene of `particles` particles and `springs` springs (the pair
/// couplings) with the given solver. Saturates rather than overflows.
pub fn estimate_bytes(particles: usize, springs: usize, solver: SolverMemory) -> SizeEstimate {
    let (n, s) = (particles as u64, springs as u64);
    let blocks = n.saturating_add(s.saturating_mul(2));
    let mut bytes = n
        .saturating_mul(PARTICLE_BYTES)
        .saturating_add(s.saturating_mul(SPRING_BYTES))
        .saturating_add(blocks.saturating_mul(BLOCK_BYTES))
        .saturating_add(n.saturating_add(s).saturating_mul(STORED_BLOCK_BYTES));
    let solver_bytes = match solver {
        SolverMemory::Multigrid => blocks
            .saturating_mul(MG_BLOCK_BYTES)
            .saturating_add(n.saturating_mul(MG_NODE_BYTES))
            .saturating_mul(2),
        SolverMemory::Pcg => 0,
        SolverMemory::Cholesky => blocks.saturating_mul(CHOLESKY_BLOCK_BYTES),
    };
    bytes = bytes.saturating_add(solver_bytes);
    SizeEstimate {
        particles,
        springs,
        blocks,
        bytes,
    }
}

/// The memory a scene may use: `KEEL_MEMORY_LIMIT` (bytes) if set, else `MemAvailable` from
/// /proc/meminfo; None when neither can be read (then nothing is checked up front). A
/// `KEEL_MEMORY_LIMIT` that is not a whole number of bytes is an error, not ignored: a limit
/// the user set and that silently did not apply would let the scene it was for through.
pub fn available_memory() -> Result<Option<u64>, String> {
    if let Some(v) = std::env::var_os(MEMORY_LIMIT_VAR) {
        return memory_limit(&v.to_string_lossy()).map(Some);
    }
    let Ok(text) = std::fs::read_to_string("/proc/meminfo") else {
        return Ok(None);
    };
    Ok(mem_available(&text))
}

/// The value of `KEEL_MEMORY_LIMIT`: a whole number of bytes.
pub fn memory_limit(value: &str) -> Result<u64, String> {
    value.trim().parse::<u64>().map_err(|_| {
        format!(
            "{MEMORY_LIMIT_VAR} = {value:?} is not a memory limit: give a whole number of \
             bytes, like 2000000000, or unset it"
        )
    })
}

/// `MemAvailable` in bytes, from the text of /proc/meminfo.
pub fn mem_available(meminfo: &str) -> Option<u64> {
    let line = meminfo.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let mut words = line["MemAvailable:".len()..].split_whitespace();
    let value: u64 = words.next()?.parse().ok()?;
    let unit = match words.next() {
        Some("kB") => 1024,
        None => 1,
        Some(_) => return None,
    };
    value.checked_mul(unit)
}

/// Refuses an estimate larger than the memory available (no check when that is unknown).
pub fn check_memory(estimate: &SizeEstimate, available: Option<u64>) -> Result<(), String> {
    match available {
        Some(avail) if estimate.bytes > avail => Err(format!(
            "out of memory: a scene of {} particles and {} springs ({} matrix blocks) needs \
             an estimated {}, more than the {} available",
            estimate.particles,
            estimate.springs,
            estimate.blocks,
            human(estimate.bytes),
            human(avail),
        )),
        _ => Ok(()),
    }
}

/// Refuses an allocation of `bytes` for `what` larger than the memory available.
pub fn check_allocation(bytes: u64, what: &str) -> Result<(), String> {
    match available_memory()? {
        Some(avail) if bytes > avail => Err(format!(
            "out of memory: {what} needs {}, more than the {} available",
            human(bytes),
            human(avail)
        )),
        _ => Ok(()),
    }
}

/// Bytes in binary units and exactly, for messages: "1.5 GiB (1610612736 bytes)".
pub fn human(bytes: u64) -> String {
    const UNITS: [&str; 5] = ["bytes", "KiB", "MiB", "GiB", "TiB"];
    let mut v = bytes as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{bytes} bytes")
    } else {
        format!("{v:.1} {} ({bytes} bytes)", UNITS[u])
    }
}

/// Reads a scene file of at most [`MAX_SCENE_FILE_BYTES`]: the size is checked from the
/// metadata before reading, and the read is bounded (a file that grows meanwhile is refused
/// too). The error does not name the file; the caller's does.
pub fn read_scene_file(path: &Path) -> Result<String, String> {
    read_bounded(path, MAX_SCENE_FILE_BYTES)
}

fn too_big(size: u64, limit: u64) -> String {
    format!(
        "the scene file is {}, over the limit of {}",
        human(size),
        human(limit)
    )
}

/// Reads a text file of at most `limit` bytes (see [`read_scene_file`]).
pub fn read_bounded(path: &Path, limit: u64) -> Result<String, String> {
    let file = std::fs::File::open(path).map_err(|e| format!("cannot read: {e}"))?;
    let size = file
        .metadata()
        .map_err(|e| format!("cannot read: {e}"))?
        .len();
    if size > limit {
        return Err(too_big(size, limit));
    }
    let mut bytes = Vec::new();
    bytes
        .try_reserve_exact(size as usize)
        .map_err(|_| format!("out of memory reading {size} bytes"))?;
    file.take(limit + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| format!("cannot read: {e}"))?;
    if bytes.len() as u64 > limit {
        return Err(too_big(bytes.len() as u64, limit));
    }
    String::from_utf8(bytes).map_err(|e| format!("cannot read: not UTF-8 ({e})"))
}
