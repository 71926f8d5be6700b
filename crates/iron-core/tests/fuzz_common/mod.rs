//! Structure-aware fuzzing of file parsers on top of proptest, shared by iron-core's
//! `tests/fuzz_parsers.rs` and iron-neural's `tests/fuzz_checkpoint.rs` (through `#[path]`).
//!
//! A [`Target`] is a set of valid seed files (built by the test, so every case starts past the
//! headers) and a parse function. Every case takes one seed and applies a few [`Mutation`]s: bit
//! flips, byte sets, truncation, deletion, insertion, repetition of a range, replacement or
//! insertion of a token (runs of letters, digits and `._-+<>|`, so numbers in text, JSON and
//! `.npy`/PLY headers) by a dictionary entry (`4294967295`, `-1`, `nan`, `1e308`, dtype and
//! keyword names, ...), and overwriting of a 1/2/4/8-byte integer with an extreme value (counts of
//! binary files). Before the random cases a deterministic pass parses every seed truncated at
//! every length, with every token replaced by every dictionary entry, and with extreme values
//! written over every aligned 4- and 8-byte word (each strided above a cap).
//!
//! Properties checked for every input:
//! - the parser returns (`Ok` or `Err`) and does not panic (proptest catches the panic and
//!   shrinks the input);
//! - no single allocation is larger than the target's bound for the input's size (a counting
//!   global allocator, per thread): a buffer sized by a count read from the file and not checked
//!   against the bytes that remain fails here; above 1 GiB the allocator refuses (so a huge
//!   `Vec::with_capacity` aborts the test binary rather than the machine);
//! - no case takes longer than [`CASE_SECONDS`], and a watchdog aborts the process, printing the
//!   input, when one case runs for [`HANG_SECONDS`] (a hang);
//! - an error names the file (the seed's label).
//!
//! Environment: `IRON_FUZZ_CASES` (random cases per target and round; each target has a default
//! sized for CI), `IRON_FUZZ_SECONDS` (long runs: rounds with fresh seeds until that many seconds
//! are spent), `IRON_FUZZ_SEED` (base seed, default 0, so CI is deterministic). Each target prints
//! a line `fuzz NAME: N inputs (D deterministic + R random in K rounds, A accepted) in S s` to
//! stderr (A: inputs the parser accepted, how far past the checks the mutations get).

#![allow(dead_code)] // Each test binary uses a part of this module.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use proptest::collection::vec;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestCaseError, TestError, TestRng, TestRunner};

/// A case slower than this fails (parsers of these small inputs take microseconds).
pub const CASE_SECONDS: f64 = 5.0;
/// A case running this long is a hang: the watchdog prints the input and aborts.
pub const HANG_SECONDS: u64 = 60;
/// Inputs are not grown past this size by mutations.
const MAX_INPUT: usize = 1 << 20;
/// Allocations above this are refused while a parser runs (the test binary then aborts).
const REFUSE_ABOVE: usize = 1 << 30;
/// Deterministic token replacements per seed above which they are strided.
const TOKEN_PASS_CAP: usize = 6000;

// ---------------------------------------------------------------------------------------------
// Allocation tracking

/// The system allocator, noting the largest single request made by a thread while it is armed.
pub struct PeakAlloc;

thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static PEAK: Cell<usize> = const { Cell::new(0) };
}

/// Notes a request of `size` bytes; true when it must be refused.
fn note(size: usize) -> bool {
    if !ARMED.try_with(Cell::get).unwrap_or(false) {
        return false;
    }
    let _ = PEAK.try_with(|p| p.set(p.get().max(size)));
    size > REFUSE_ABOVE
}

// SAFETY: every method forwards to `System` with the same arguments, or returns null (a valid
// "allocation failed" answer) without touching memory.
unsafe impl GlobalAlloc for PeakAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if note(layout.size()) {
            return std::ptr::null_mut();
        }
        // SAFETY: the caller's contract for `alloc` is passed on unchanged.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if note(layout.size()) {
            return std::ptr::null_mut();
        }
        // SAFETY: as for `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System` with this layout (this allocator never hands out
        // anything else).
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if note(new_size) {
            return std::ptr::null_mut();
        }
        // SAFETY: as for `dealloc`; the caller guarantees `new_size` is valid for `layout`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: PeakAlloc = PeakAlloc;

/// Disarms the tracking when dropped (also when the parser panics).
struct Armed;

impl Armed {
    fn new() -> Self {
        PEAK.with(|p| p.set(0));
        ARMED.with(|a| a.set(true));
        Self
    }
    fn peak() -> usize {
        PEAK.with(Cell::get)
    }
}

impl Drop for Armed {
    fn drop(&mut self) {
        ARMED.with(|a| a.set(false));
    }
}

/// Runs `f` and returns its result with the largest single allocation it made.
pub fn peak_allocation<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let armed = Armed::new();
    let out = f();
    let peak = Armed::peak();
    drop(armed);
    (out, peak)
}

/// A temporary folder for targets that read their input from a file, in memory (`/dev/shm`)
/// where there is one: rewriting a file on a disk mounted with `discard` costs milliseconds.
pub fn scratch_dir() -> tempfile::TempDir {
    let shm = std::path::Path::new("/dev/shm");
    if shm.is_dir()
        && let Ok(d) = tempfile::Builder::new().prefix("iron-fuzz").tempdir_in(shm)
    {
        return d;
    }
    tempfile::tempdir().expect("a temporary folder")
}

// ---------------------------------------------------------------------------------------------
// Inputs

/// One valid file a target starts from.
#[derive(Clone, Debug)]
pub struct Seed {
    /// The file's name, which every error must mention (e.g. `cameras.bin`).
    pub label: String,
    pub bytes: Vec<u8>,
}

impl Seed {
    pub fn new(label: impl Into<String>, bytes: impl Into<Vec<u8>>) -> Self {
        Self {
            label: label.into(),
            bytes: bytes.into(),
        }
    }
}

/// Values worth writing where a binary file holds a count, a size or a float.
const INTEGERS: &[u64] = &[
    0,
    1,
    2,
    3,
    4,
    7,
    8,
    16,
    0x7f,
    0x80,
    0xff,
    0x100,
    0x7fff,
    0x8000,
    0xffff,
    0x1_0000,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_fffe,
    0xffff_ffff,
    0x1_0000_0000,
    0x1_0000_0001,
    0x0010_0000_0000,
    0x7fff_ffff_ffff_ffff,
    0x8000_0000_0000_0000,
    0xffff_ffff_ffff_fffe,
    0xffff_ffff_ffff_ffff,
    0x7ff8_0000_0000_0000, // f64 NaN
    0x7ff0_0000_0000_0000, // f64 +inf
    0xfff0_0000_0000_0000, // f64 -inf
    0x7fe1_ccf3_85eb_c8a0, // f64 1e308
    0x0000_0000_0000_0001, // f64 smallest subnormal
    0x3d71_9799_812d_ea11, // f64 1e-12
    0x41ed_cd65_0000_0000, // f64 4e9
    0x7fc0_0000,           // f32 NaN
    0x7f80_0000,           // f32 +inf
    0x7f7f_ffff,           // f32 max
];

/// Tokens for every text format (numbers that overflow, non-finite spellings, punctuation).
pub const COMMON_TOKENS: &[&str] = &[
    "0",
    "1",
    "-1",
    "-0",
    "2",
    "3",
    "255",
    "256",
    "65535",
    "65536",
    "2147483647",
    "2147483648",
    "-2147483649",
    "4294967295",
    "4294967296",
    "9223372036854775807",
    "-9223372036854775808",
    "18446744073709551615",
    "18446744073709551616",
    "99999999999999999999999999",
    "4e9",
    "2e6",
    "1e-12",
    "1e308",
    "-1e308",
    "1e309",
    "1e-320",
    "0.5",
    "-0.5",
    "3.14159",
    "nan",
    "NaN",
    "-nan",
    "inf",
    "-inf",
    "Infinity",
    "-Infinity",
    "0x10",
    "1_000",
    "+1",
    "",
    " ",
    "\n",
    "\r\n",
    "\t",
    "\0",
    "#",
    ",",
    ".",
    ":",
    ";",
    "'",
    "\"",
    "\\",
    "(",
    ")",
    "[",
    "]",
    "{",
    "}",
    "/",
    "//",
    "null",
    "true",
    "false",
    "True",
    "False",
    "[]",
    "{}",
    "\"\"",
    "[[[[[[[[",
    "\u{feff}",
    "\u{e9}",
    "\u{fffd}",
    "\u{10ffff}",
];

/// One change to an input. Positions are taken modulo the current length (plus one).
#[derive(Clone, Debug)]
pub enum Mutation {
    FlipBit {
        at: usize,
        bit: u8,
    },
    SetByte {
        at: usize,
        value: u8,
    },
    Truncate {
        at: usize,
    },
    Delete {
        at: usize,
        len: u8,
    },
    Insert {
        at: usize,
        bytes: Vec<u8>,
    },
    Repeat {
        at: usize,
        len: u8,
        times: u16,
    },
    ReplaceToken {
        index: usize,
        with: &'static str,
    },
    InsertToken {
        index: usize,
        with: &'static str,
    },
    Integer {
        at: usize,
        width: u8,
        value: u64,
        big_endian: bool,
        aligned: bool,
    },
}

fn is_token_byte(b: u8) -> bool {
    b.is_ascii_alphanumeric() || b"._-+<>|".contains(&b)
}

/// Byte ranges of the tokens of `bytes`.
pub fn tokens(bytes: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = None;
    for (i, &b) in bytes.iter().enumerate() {
        match (is_token_byte(b), start) {
            (true, None) => start = Some(i),
            (false, Some(s)) => {
                out.push((s, i));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        out.push((s, bytes.len()));
    }
    out
}

impl Mutation {
    /// Applies the mutation (nothing when it would grow the input past [`MAX_INPUT`]).
    pub fn apply(&self, b: &mut Vec<u8>) {
        let pos = |at: usize, len: usize| at % (len + 1);
        match self {
            Self::FlipBit { at, bit } => {
                if !b.is_empty() {
                    let i = at % b.len();
                    b[i] ^= 1 << (bit % 8);
                }
            }
            Self::SetByte { at, value } => {
                if !b.is_empty() {
                    let i = at % b.len();
                    b[i] = *value;
                }
            }
            Self::Truncate { at } => b.truncate(pos(*at, b.len())),
            Self::Delete { at, len } => {
                let s = pos(*at, b.len());
                let e = (s + *len as usize).min(b.len());
                b.drain(s..e);
            }
            Self::Insert { at, bytes } => {
                if b.len() + bytes.len() <= MAX_INPUT {
                    let s = pos(*at, b.len());
                    b.splice(s..s, bytes.iter().copied());
                }
            }
            Self::Repeat { at, len, times } => {
                let s = pos(*at, b.len());
                let e = (s + *len as usize).min(b.len());
                let chunk = b[s..e].to_vec();
                if b.len() + chunk.len() * *times as usize <= MAX_INPUT {
                    let extra: Vec<u8> = chunk.repeat(*times as usize);
                    b.splice(e..e, extra);
                }
            }
            Self::ReplaceToken { index, with } | Self::InsertToken { index, with } => {
                let toks = tokens(b);
                if toks.is_empty() || b.len() + with.len() + 1 > MAX_INPUT {
                    return;
                }
                let (s, e) = toks[index % toks.len()];
                if matches!(self, Self::ReplaceToken { .. }) {
                    b.splice(s..e, with.bytes());
                } else {
                    let mut w = with.as_bytes().to_vec();
                    w.push(b' ');
                    b.splice(s..s, w);
                }
            }
            Self::Integer {
                at,
                width,
                value,
                big_endian,
                aligned,
            } => {
                let w = match width % 4 {
                    0 => 1,
                    1 => 2,
                    2 => 4,
                    _ => 8,
                };
                if b.len() < w {
                    return;
                }
                let mut s = at % (b.len() - w + 1);
                if *aligned {
                    s -= s % w;
                }
                let bytes = if *big_endian {
                    value.to_be_bytes()[8 - w..].to_vec()
                } else {
                    value.to_le_bytes()[..w].to_vec()
                };
                b[s..s + w].copy_from_slice(&bytes);
            }
        }
    }
}

fn mutation(dict: Vec<&'static str>) -> impl Strategy<Value = Mutation> {
    let at = || prop_oneof![3 => any::<usize>(), 1 => 0usize..64];
    let word = proptest::sample::select(dict);
    let integer = prop_oneof![
        4 => proptest::sample::select(INTEGERS.to_vec()),
        1 => any::<u64>(),
    ];
    prop_oneof![
        2 => (at(), 0u8..8).prop_map(|(at, bit)| Mutation::FlipBit { at, bit }),
        1 => (at(), any::<u8>()).prop_map(|(at, value)| Mutation::SetByte { at, value }),
        1 => at().prop_map(|at| Mutation::Truncate { at }),
        1 => (at(), any::<u8>()).prop_map(|(at, len)| Mutation::Delete { at, len }),
        1 => (at(), vec(any::<u8>(), 1..8)).prop_map(|(at, bytes)| Mutation::Insert { at, bytes }),
        1 => (at(), any::<u8>(), prop_oneof![1u16..4, 1u16..2000])
            .prop_map(|(at, len, times)| Mutation::Repeat { at, len, times }),
        4 => (any::<usize>(), word.clone())
            .prop_map(|(index, with)| Mutation::ReplaceToken { index, with }),
        1 => (any::<usize>(), word).prop_map(|(index, with)| Mutation::InsertToken { index, with }),
        3 => (at(), 0u8..4, integer, any::<bool>(), any::<bool>()).prop_map(
            |(at, width, value, big_endian, aligned)| Mutation::Integer {
                at,
                width,
                value,
                big_endian,
                aligned
            }
        ),
    ]
}

/// The seed index and the mutations of one random case.
#[derive(Clone, Debug)]
pub struct Case {
    pub seed: usize,
    pub mutations: Vec<Mutation>,
}

// ---------------------------------------------------------------------------------------------
// Targets

/// What to fuzz.
pub struct Target {
    /// Names the target in messages and derives its random seed.
    pub name: &'static str,
    pub seeds: Vec<Seed>,
    /// Tokens of the format, added to [`COMMON_TOKENS`].
    pub tokens: &'static [&'static str],
    /// Random cases per round when `IRON_FUZZ_CASES` is not set.
    pub default_cases: u32,
    /// The largest single allocation allowed for an input of `n` bytes is
    /// `alloc_per_byte * n + alloc_slack`: the decoded data may be a few times larger than the
    /// bytes that encode it, never sized by an unchecked count.
    pub alloc_per_byte: usize,
    pub alloc_slack: usize,
}

/// What a fuzz run did.
#[derive(Clone, Copy, Debug)]
pub struct Summary {
    pub deterministic: u64,
    pub random: u64,
    pub rounds: u64,
    /// Inputs the parser accepted (`Ok`), shrinking steps included.
    pub accepted: u64,
    pub seconds: f64,
}

fn env_u64(name: &str) -> Option<u64> {
    let v = std::env::var(name).ok()?;
    Some(
        v.trim()
            .parse()
            .unwrap_or_else(|_| panic!("{name}={v} is not a number")),
    )
}

/// `bytes` escaped for a message (the first 4 KiB).
pub fn escaped(bytes: &[u8]) -> String {
    let shown = &bytes[..bytes.len().min(4096)];
    let mut s = format!("{} bytes: b\"{}\"", bytes.len(), shown.escape_ascii());
    if shown.len() < bytes.len() {
        s.push_str(" ...");
    }
    s
}

/// The input in progress and when it started.
type InProgress = Arc<Mutex<Option<(Instant, Vec<u8>)>>>;

/// Watches the case in progress; aborts the process when one runs for [`HANG_SECONDS`].
struct Watchdog {
    current: InProgress,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Watchdog {
    fn start(name: &'static str) -> Self {
        let current: InProgress = Arc::default();
        let stop = Arc::new(AtomicBool::new(false));
        let (c, s) = (Arc::clone(&current), Arc::clone(&stop));
        let thread = std::thread::spawn(move || {
            while !s.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(200));
                let guard = c.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                if let Some((t, input)) = guard.as_ref()
                    && t.elapsed() > Duration::from_secs(HANG_SECONDS)
                {
                    eprintln!(
                        "fuzz {name}: one input has run for {HANG_SECONDS} s (a hang): {}",
                        escaped(input)
                    );
                    std::process::abort();
                }
            }
        });
        Self {
            current,
            stop,
            thread: Some(thread),
        }
    }

    fn begin(&self, input: &[u8]) {
        *self
            .current
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) =
            Some((Instant::now(), input.to_vec()));
    }

    fn end(&self) {
        *self
            .current
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = None;
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

thread_local! {
    /// Set while this thread parses a fuzz input: its panics are caught and reported with the
    /// input, so the panic hook stays quiet (proptest's shrinking panics many times).
    static QUIET: Cell<bool> = const { Cell::new(false) };
    static LAST_PANIC: std::cell::RefCell<String> = const { std::cell::RefCell::new(String::new()) };
    /// Inputs this thread's parser accepted (how deep the mutations get, for the summary).
    static PARSED_OK: Cell<u64> = const { Cell::new(0) };
}

/// Installs (once) a panic hook that records, instead of printing, the panics of threads that
/// are parsing a fuzz input; other threads' panics print as usual.
fn install_panic_hook() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if QUIET.try_with(Cell::get).unwrap_or(false) {
                let _ = LAST_PANIC.try_with(|p| *p.borrow_mut() = info.to_string());
            } else {
                previous(info);
            }
        }));
    });
}

/// Parses one input and checks the properties; `Err` says which one failed.
fn check<F>(
    target: &Target,
    seed: &Seed,
    input: &[u8],
    parse: &F,
    dog: &Watchdog,
) -> Result<(), String>
where
    F: Fn(&Seed, &[u8]) -> anyhow::Result<()>,
{
    dog.begin(input);
    let t0 = Instant::now();
    QUIET.with(|q| q.set(true));
    let (result, peak) = peak_allocation(|| {
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| parse(seed, input)))
    });
    QUIET.with(|q| q.set(false));
    let seconds = t0.elapsed().as_secs_f64();
    dog.end();
    if matches!(result, Ok(Ok(()))) {
        PARSED_OK.with(|n| n.set(n.get() + 1));
    }
    let Ok(result) = result else {
        return Err(format!(
            "panicked: {}",
            LAST_PANIC.with(|p| p.borrow().clone())
        ));
    };
    let bound = target.alloc_per_byte * input.len() + target.alloc_slack;
    let mut problems = String::new();
    if peak > bound {
        let _ = write!(
            problems,
            "allocated {peak} bytes at once for a {}-byte input (bound {bound}); ",
            input.len()
        );
    }
    if seconds > CASE_SECONDS {
        let _ = write!(problems, "took {seconds:.2} s (limit {CASE_SECONDS} s); ");
    }
    if let Err(e) = &result {
        let msg = format!("{e:#}");
        if !msg.contains(&seed.label) {
            let _ = write!(problems, "the error does not name {}: {msg}; ", seed.label);
        }
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(problems)
    }
}

/// Applies a case's mutations to its seed.
pub fn build(seeds: &[Seed], case: &Case) -> Vec<u8> {
    let mut b = seeds[case.seed].bytes.clone();
    for m in &case.mutations {
        m.apply(&mut b);
    }
    b
}

/// Runs the deterministic pass and the random cases of `target` (see the module docs); panics
/// with the (shrunk) failing input when a property fails.
pub fn fuzz<F>(target: &Target, parse: F) -> Summary
where
    F: Fn(&Seed, &[u8]) -> anyhow::Result<()>,
{
    let start = Instant::now();
    PARSED_OK.with(|n| n.set(0));
    install_panic_hook();
    let dog = Watchdog::start(target.name);
    let dict: Vec<&'static str> = COMMON_TOKENS.iter().chain(target.tokens).copied().collect();
    for (i, seed) in target.seeds.iter().enumerate() {
        if let Err(e) = parse(seed, &seed.bytes) {
            panic!(
                "fuzz {}: valid seed {i} ({}) fails: {e:#}",
                target.name, seed.label
            );
        }
        if let Err(e) = check(target, seed, &seed.bytes, &parse, &dog) {
            panic!("fuzz {}: valid seed {i} ({}): {e}", target.name, seed.label);
        }
    }

    // Deterministic pass: every truncation, every token replaced by every dictionary entry.
    let mut deterministic = 0u64;
    for seed in &target.seeds {
        let fail = |what: String, input: &[u8], e: &str| -> ! {
            panic!(
                "fuzz {}: {} {what}: {e}\ninput {}",
                target.name,
                seed.label,
                escaped(input)
            )
        };
        for len in 0..seed.bytes.len() {
            let input = &seed.bytes[..len];
            if let Err(e) = check(target, seed, input, &parse, &dog) {
                fail(format!("truncated to {len} bytes"), input, &e);
            }
            deterministic += 1;
        }
        let toks = tokens(&seed.bytes);
        let total = toks.len() * dict.len();
        let stride = total.div_ceil(TOKEN_PASS_CAP).max(1);
        for k in (0..total).step_by(stride) {
            let (index, with) = (k / dict.len(), dict[k % dict.len()]);
            let mut input = seed.bytes.clone();
            Mutation::ReplaceToken { index, with }.apply(&mut input);
            if let Err(e) = check(target, seed, &input, &parse, &dog) {
                fail(
                    format!("with token {index} replaced by {with:?}"),
                    &input,
                    &e,
                );
            }
            deterministic += 1;
        }
        // Binary fields: extreme values written over every aligned 4- and 8-byte word.
        let values = [
            u64::MAX,
            0xffff_ffff,
            0x8000_0000,
            0x1_0000_0000,
            0x7fff_ffff_ffff_ffff,
            0x7ff8_0000_0000_0000,
            0x7fe1_ccf3_85eb_c8a0,
        ];
        let words: Vec<(usize, u8, u64)> = (0..seed.bytes.len() / 4)
            .flat_map(|w| {
                values
                    .iter()
                    .flat_map(move |&v| [(w * 4, 2u8, v), (w * 4, 3u8, v)])
            })
            .collect();
        let stride = words.len().div_ceil(TOKEN_PASS_CAP).max(1);
        for &(at, width, value) in words.iter().step_by(stride) {
            let mut input = seed.bytes.clone();
            Mutation::Integer {
                at,
                width,
                value,
                big_endian: false,
                aligned: true,
            }
            .apply(&mut input);
            if let Err(e) = check(target, seed, &input, &parse, &dog) {
                fail(format!("with {value:#x} written at byte {at}"), &input, &e);
            }
            deterministic += 1;
        }
    }

    // Random cases, in rounds with fresh seeds while IRON_FUZZ_SECONDS lasts.
    let cases = env_u64("IRON_FUZZ_CASES").map_or(target.default_cases, |c| {
        u32::try_from(c).unwrap_or(u32::MAX)
    });
    let seconds = env_u64("IRON_FUZZ_SECONDS").unwrap_or(0);
    let base = env_u64("IRON_FUZZ_SEED").unwrap_or(0);
    let strategy = (0..target.seeds.len(), vec(mutation(dict), 1..6))
        .prop_map(|(seed, mutations)| Case { seed, mutations });
    let (mut random, mut rounds) = (0u64, 0u64);
    loop {
        let mut rng_seed = [0u8; 32];
        let name_hash = target.name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
        });
        rng_seed[..8].copy_from_slice(&name_hash.to_le_bytes());
        rng_seed[8..16].copy_from_slice(&base.to_le_bytes());
        rng_seed[16..24].copy_from_slice(&rounds.to_le_bytes());
        let config = Config {
            cases,
            failure_persistence: None,
            max_shrink_iters: 20_000,
            max_shrink_time: 120_000,
            ..Config::default()
        };
        let mut runner =
            TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &rng_seed));
        let seeds = &target.seeds;
        let result = runner.run(&strategy, |case| {
            let input = build(seeds, &case);
            check(target, &seeds[case.seed], &input, &parse, &dog).map_err(TestCaseError::fail)
        });
        match result {
            Ok(()) => {}
            Err(TestError::Fail(reason, case)) => panic!(
                "fuzz {} (IRON_FUZZ_SEED={base}, round {rounds}): {reason}\nminimal case: {case:?}\n\
                 seed {}, input {}",
                target.name,
                target.seeds[case.seed].label,
                escaped(&build(seeds, &case))
            ),
            Err(TestError::Abort(reason)) => panic!("fuzz {}: aborted: {reason}", target.name),
        }
        random += u64::from(cases);
        rounds += 1;
        if start.elapsed().as_secs() >= seconds {
            break;
        }
    }
    let summary = Summary {
        deterministic,
        random,
        rounds,
        accepted: PARSED_OK.with(Cell::get),
        seconds: start.elapsed().as_secs_f64(),
    };
    eprintln!(
        "fuzz {}: {} inputs ({} deterministic + {} random in {} rounds, {} accepted) in {:.1} s",
        target.name,
        summary.deterministic + summary.random,
        summary.deterministic,
        summary.random,
        summary.rounds,
        summary.accepted,
        summary.seconds
    );
    summary
}
