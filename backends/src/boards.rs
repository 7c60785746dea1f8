//! Board profiles: the boards Trellis deploys to, as data.
//!
//! A profile names the board, says in one line what it is, lists the precisions it runs
//! and, in its `[target]` table, which target computes for it (`kind`) with that target's
//! own typed limits (the Edge TPU's parameter cache, a GPU's TensorRT versions, a DPU's
//! cores …). Profiles are parsed and validated once, at load: unknown fields, a precision
//! the target cannot emit or a malformed TensorRT version are refused with the file named.
//!
//! The built-in profiles (`backends/boards/*.toml`) are compiled in. A user adds a board
//! with `--board FILE.toml`, or by putting profiles in the folder `TRELLIS_BOARDS` names;
//! either is validated exactly as the built-in ones.

use crate::Precision;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The environment variable naming a folder of extra board profiles.
pub const BOARDS_ENV: &str = "TRELLIS_BOARDS";

/// One board.
#[derive(Clone, Debug, PartialEq)]
pub struct Board {
    /// Name used on the command line.
    pub name: String,
    /// One line for `trellis boards`.
    pub description: String,
    /// Precisions the board runs, its default first.
    pub precisions: Vec<Precision>,
    /// The target and its limits.
    pub profile: Profile,
}

/// The target of a board and its typed limits (`[target]` of the profile, `kind` naming
/// the target).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Profile {
    /// Google's Edge TPU (TFLite int8 plus its compiler's rules).
    Edgetpu(crate::tflite::EdgetpuProfile),
    /// TFLite on a CPU.
    Tflite(crate::tflite::TfliteProfile),
    /// NVIDIA TensorRT.
    Tensorrt(crate::tensorrt::TensorrtProfile),
    /// AMD/Xilinx Vitis AI DPU.
    Dpu(crate::dpu::DpuProfile),
    /// FINN dataflow on the programmable logic.
    Finn(crate::finn::FinnProfile),
}

impl Profile {
    /// The target's name (`kind` in the profile).
    pub fn kind(&self) -> &'static str {
        match self {
            Profile::Edgetpu(_) => "edgetpu",
            Profile::Tflite(_) => "tflite",
            Profile::Tensorrt(_) => "tensorrt",
            Profile::Dpu(_) => "dpu",
            Profile::Finn(_) => "finn",
        }
    }
}

/// A profile file as written (`[target]` kept whole until the target is known).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ProfileFile {
    name: String,
    description: String,
    precisions: Vec<String>,
    target: Profile,
}

/// What `trellis boards --json` prints of a board.
#[derive(Serialize)]
struct Listed<'a> {
    name: &'a str,
    description: &'a str,
    target: &'static str,
    precisions: Vec<String>,
    profile: &'a Profile,
}

impl Serialize for Board {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        Listed {
            name: &self.name,
            description: &self.description,
            target: self.profile.kind(),
            precisions: self.precisions.iter().map(|p| p.name()).collect(),
            profile: &self.profile,
        }
        .serialize(s)
    }
}

/// Why a profile is invalid, or a board unknown.
#[derive(Debug, thiserror::Error)]
pub enum BoardError {
    /// The TOML does not parse or does not have the profile's fields.
    #[error("board profile {file}: {message}")]
    Parse {
        /// Profile file name.
        file: String,
        /// What is wrong.
        message: String,
    },
    /// A name is unknown.
    #[error("no board {0:?} (boards: {1})")]
    Unknown(String, String),
    /// A profile file or folder cannot be read.
    #[error("cannot read board profile {path}: {message}")]
    Read {
        /// The path.
        path: String,
        /// The OS error.
        message: String,
    },
    /// Two profiles name the same board.
    #[error("board {name:?} is defined twice ({first} and {second})")]
    Duplicate {
        /// The board.
        name: String,
        /// One definition.
        first: String,
        /// The other.
        second: String,
    },
}

/// The profiles shipped with Trellis, by file name.
const PROFILES: &[(&str, &str)] = &[
    (
        "coral-devboard.toml",
        include_str!("../boards/coral-devboard.toml"),
    ),
    ("coral-usb.toml", include_str!("../boards/coral-usb.toml")),
    ("cpu-tflite.toml", include_str!("../boards/cpu-tflite.toml")),
    (
        "jetson-nano-2gb.toml",
        include_str!("../boards/jetson-nano-2gb.toml"),
    ),
    (
        "jetson-nano-4gb.toml",
        include_str!("../boards/jetson-nano-4gb.toml"),
    ),
    ("jetson-tx2.toml", include_str!("../boards/jetson-tx2.toml")),
    ("rtx3090.toml", include_str!("../boards/rtx3090.toml")),
    ("h100.toml", include_str!("../boards/h100.toml")),
    ("zcu104.toml", include_str!("../boards/zcu104.toml")),
    ("kv260.toml", include_str!("../boards/kv260.toml")),
    (
        "kv260-b3136.toml",
        include_str!("../boards/kv260-b3136.toml"),
    ),
    ("zcu102.toml", include_str!("../boards/zcu102.toml")),
    (
        "zcu104-finn.toml",
        include_str!("../boards/zcu104-finn.toml"),
    ),
];

/// Largest profile file read (a profile is a few hundred bytes).
const MAX_PROFILE_BYTES: u64 = 1 << 16;

/// Parses and validates one profile; `file` is its file name (the board's name plus
/// `.toml`).
pub fn parse(file: &str, text: &str) -> Result<Board, BoardError> {
    let err = |message: String| BoardError::Parse {
        file: file.to_string(),
        message,
    };
    let p: ProfileFile = toml::from_str(text).map_err(|e| err(e.to_string()))?;
    if format!("{}.toml", p.name) != file {
        return Err(err(format!(
            "name {:?} does not match the file name",
            p.name
        )));
    }
    // the name also names the board's bundle folder in `trellis deploy --out DIR`
    let plain = |c: char| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.');
    if !p.name.chars().all(plain) || !p.name.starts_with(|c: char| c.is_ascii_alphanumeric()) {
        return Err(err(format!(
            "name {:?} is not a plain name (a letter or digit, then letters, digits, '-', '_', '.')",
            p.name
        )));
    }
    if p.precisions.is_empty() {
        return Err(err("no precisions".into()));
    }
    let target = crate::target_of_profile(&p.target);
    let mut precisions = Vec::new();
    for s in &p.precisions {
        let prec = Precision::parse(s).map_err(|e| err(e.to_string()))?;
        if !target.supports(prec) {
            return Err(err(format!(
                "precision {s:?} is not one the {} target emits ({})",
                target.name(),
                target.precision_forms()
            )));
        }
        precisions.push(prec);
    }
    crate::target_of_profile(&p.target)
        .validate(&p.target)
        .map_err(|e| err(e.to_string()))?;
    Ok(Board {
        name: p.name,
        description: p.description,
        precisions,
        profile: p.target,
    })
}

/// Reads and validates a profile file.
pub fn load(path: &Path) -> Result<Board, BoardError> {
    let read_err = |message: String| BoardError::Read {
        path: path.display().to_string(),
        message,
    };
    let meta = std::fs::metadata(path).map_err(|e| read_err(e.to_string()))?;
    if !meta.is_file() {
        return Err(read_err("not a regular file".into()));
    }
    if meta.len() > MAX_PROFILE_BYTES {
        return Err(read_err(format!(
            "{} bytes; a profile is at most {MAX_PROFILE_BYTES}",
            meta.len()
        )));
    }
    let text = std::fs::read_to_string(path).map_err(|e| read_err(e.to_string()))?;
    let file = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    parse(&file, &text)
}

/// The built-in boards, sorted by name.
pub fn builtin() -> Result<Vec<Board>, BoardError> {
    let mut v: Vec<Board> = PROFILES
        .iter()
        .map(|(f, t)| parse(f, t))
        .collect::<Result<_, _>>()?;
    v.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(v)
}

/// Every board: the built-in ones and the profiles (`*.toml`) in the `TRELLIS_BOARDS`
/// folder, sorted by name. A name defined twice is an error.
pub fn all() -> Result<Vec<Board>, BoardError> {
    let mut boards: Vec<(Board, String)> = builtin()?
        .into_iter()
        .map(|b| (b, "built in".to_string()))
        .collect();
    if let Some(dir) = std::env::var_os(BOARDS_ENV).filter(|d| !d.is_empty()) {
        let dir = Path::new(&dir);
        let read_err = |message: String| BoardError::Read {
            path: dir.display().to_string(),
            message: format!("{message} (the folder {BOARDS_ENV} names)"),
        };
        let mut files: Vec<_> = std::fs::read_dir(dir)
            .map_err(|e| read_err(e.to_string()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .collect();
        files.sort();
        for f in files {
            boards.push((load(&f)?, f.display().to_string()));
        }
    }
    boards.sort_by(|a, b| a.0.name.cmp(&b.0.name));
    for pair in boards.windows(2) {
        if pair[0].0.name == pair[1].0.name {
            return Err(BoardError::Duplicate {
                name: pair[0].0.name.clone(),
                first: pair[0].1.clone(),
                second: pair[1].1.clone(),
            });
        }
    }
    Ok(boards.into_iter().map(|(b, _)| b).collect())
}

/// The board `name` names: a profile file when it ends in `.toml`, else a board of
/// [`all`].
pub fn find(name: &str) -> Result<Board, BoardError> {
    if name.ends_with(".toml") {
        return load(Path::new(name));
    }
    let boards = all()?;
    let list = boards
        .iter()
        .map(|b| b.name.as_str())
        .collect::<Vec<_>>()
        .join(", ");
    boards
        .into_iter()
        .find(|b| b.name == name)
        .ok_or(BoardError::Unknown(name.to_string(), list))
}

impl Board {
    /// The board's default precision (its first).
    pub fn default_precision(&self) -> Precision {
        self.precisions[0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trellis_passes::quantize::Scheme;

    #[test]
    fn every_profile_loads_and_names_its_scheme() {
        let boards = builtin().unwrap();
        assert_eq!(boards.len(), 13);
        let scheme = |n: &str| {
            let b = find(n).unwrap();
            crate::target_of(&b).scheme(&b, b.default_precision())
        };
        assert_eq!(scheme("coral-devboard"), Scheme::Edgetpu);
        assert_eq!(scheme("cpu-tflite"), Scheme::Tflite);
        assert_eq!(scheme("jetson-tx2"), Scheme::Tensorrt);
        assert_eq!(scheme("kv260"), Scheme::Dpu);
        assert_eq!(
            scheme("zcu104-finn"),
            Scheme::Nbit {
                weight_bits: 4,
                act_bits: 4
            }
        );
        let tx2 = find("jetson-tx2").unwrap();
        assert_eq!(tx2.default_precision(), Precision::Fp16);
        assert_eq!(
            crate::target_of(&tx2).numerics(&tx2, Precision::Fp16),
            crate::Numerics::Fp16Storage
        );
        let Profile::Tensorrt(nano) = find("jetson-nano-2gb").unwrap().profile else {
            panic!("the Nano is a TensorRT board")
        };
        assert_eq!(
            nano.versions
                .iter()
                .map(|v| v.to_string())
                .collect::<Vec<_>>(),
            ["8.2.1"]
        );
        let Profile::Tensorrt(h100) = find("h100").unwrap().profile else {
            panic!("the H100 is a TensorRT board")
        };
        assert_eq!(
            h100.versions.iter().map(|v| v.number()).collect::<Vec<_>>(),
            [101601, 110400]
        );
        assert!(h100.fast_int8);
        assert!(find("nope").unwrap_err().to_string().contains("coral-usb"));
    }

    #[test]
    fn invalid_profiles_are_refused() {
        let bad = |text: &str| parse("x.toml", text).unwrap_err().to_string();
        assert!(bad("name = \"x\"\n").contains("missing field"));
        for name in ["..", ".x", "a b", "-x", ""] {
            let text = format!(
                "name = {name:?}\ndescription = \"d\"\nprecisions = [\"int8\"]\n[target]\nkind = \"tflite\"\n"
            );
            let e = parse(&format!("{name}.toml"), &text)
                .unwrap_err()
                .to_string();
            assert!(e.contains("not a plain name"), "{name:?}: {e}");
        }
        let base = "name = \"x\"\ndescription = \"d\"\nprecisions = [\"int8\"]\n";
        let trt = |extra: &str| format!("{base}[target]\nkind = \"tensorrt\"\n{extra}");
        assert!(bad(&trt("")).contains("missing field `versions`"));
        assert!(
            bad(&trt(
                "versions = []\ncompute_capability = \"8.6\"\nfast_int8 = true\nmemory_bytes = 1\n"
            ))
            .contains("names no TensorRT version")
        );
        assert!(
            bad(&trt("versions = [\"9.1.0\"]\ncompute_capability = \"8.6\"\nfast_int8 = true\nmemory_bytes = 1\n"))
                .contains("TensorRT 8, 10 and 11")
        );
        assert!(
            bad(&trt("versions = [\"10.1.0\"]\ncompute_capability = \"8.6\"\nfast_int8 = true\nmemory_bytes = 1\ncolour = 1\n"))
                .contains("unknown field")
        );
        assert!(
            bad(&format!("{base}colour = 1\n[target]\nkind = \"tflite\"\n"))
                .contains("unknown field")
        );
        assert!(bad(&format!("{base}[target]\nkind = \"gpu\"\n")).contains("unknown variant"));
        assert!(
            parse("y.toml", &format!("{base}[target]\nkind = \"tflite\"\n"))
                .unwrap_err()
                .to_string()
                .contains("does not match")
        );
        let finn = "name = \"x\"\ndescription = \"d\"\nprecisions = [\"w9a4\"]\n[target]\nkind = \"finn\"\npart = \"p\"\nclock_ns = 5.0\nmax_utilisation = 0.7\n[target.resources]\nlut = 1\nff = 1\nbram18 = 1\nuram = 1\ndsp = 1\n";
        assert!(bad(finn).contains("w9a4"));
        // a performance table with a rate a prediction cannot use
        let gpu = |rate: &str| {
            trt(&format!(
                "versions = [\"10.1.0\"]\ncompute_capability = \"8.6\"\nfast_int8 = true\nmemory_bytes = 1\n[target.perf]\ngpu = \"g\"\nfp32_tflops = {rate}\nfp16_tflops = 1.0\nint8_tops = 0.0\ntensor_cores = true\nmemory_bytes_per_s = 1.0\n"
            ))
        };
        assert!(
            parse("x.toml", &gpu("1.0")).is_ok(),
            "int8_tops 0 is allowed"
        );
        for rate in ["0.0", "-1.0", "nan"] {
            assert!(
                bad(&gpu(rate)).contains("fp32_tflops"),
                "{rate}: {}",
                bad(&gpu(rate))
            );
        }
        let cpu = format!(
            "{base}[target]\nkind = \"tflite\"\n[target.perf]\ncpu = \"c\"\nthreads = 0\nint8_gmacs_per_core = 1.0\nfp32_gmacs_per_core = 1.0\n"
        );
        assert!(bad(&cpu).contains("threads"));
        let tpu_fp32 = "name = \"x\"\ndescription = \"d\"\nprecisions = [\"fp32\"]\n[target]\nkind = \"edgetpu\"\nparameter_cache_bytes = 8388608\nbatch = 1\n";
        assert!(bad(tpu_fp32).contains("not one the edgetpu target emits"));
    }

    #[test]
    fn a_user_profile_loads_from_a_file_and_a_folder() {
        let dir = std::env::temp_dir().join(format!("trellis_boards_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("my-coral.toml");
        let text = PROFILES
            .iter()
            .find(|(n, _)| *n == "coral-usb.toml")
            .unwrap()
            .1
            .replace("name = \"coral-usb\"", "name = \"my-coral\"");
        std::fs::write(&f, text).unwrap();
        let b = find(f.to_str().unwrap()).unwrap();
        assert_eq!(b.name, "my-coral");
        assert_eq!(b.profile.kind(), "edgetpu");
        std::fs::write(dir.join("big.toml"), vec![b'#'; 70_000]).unwrap();
        assert!(
            find(dir.join("big.toml").to_str().unwrap())
                .unwrap_err()
                .to_string()
                .contains("at most")
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
