//! `trellis-codegen PROTO OUT.rs [--btree]`: compiles one `.proto` file with protox (a
//! protobuf compiler in pure Rust) and writes the prost types of its package to `OUT.rs`;
//! `--btree` makes every map field a `BTreeMap`, so messages encode in one order.
//! Run through `scripts/codegen.sh`, which prepares the inputs; never by hand.

use std::path::Path;
use std::process::ExitCode;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (proto, out, btree) = match &args[..] {
        [p, o] => (p, o, false),
        [p, o, flag] if flag == "--btree" => (p, o, true),
        _ => {
            eprintln!("usage: trellis-codegen PROTO OUT.rs [--btree]");
            return ExitCode::from(2);
        }
    };
    match generate(Path::new(proto), Path::new(out), btree) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(1)
        }
    }
}

fn generate(proto: &Path, out: &Path, btree: bool) -> Result<(), Box<dyn std::error::Error>> {
    let dir = proto.parent().ok_or("the .proto path has no folder")?;
    let fds = protox::compile([proto], [dir])?;
    let tmp = std::env::temp_dir().join(format!("trellis-codegen-{}", std::process::id()));
    std::fs::create_dir_all(&tmp)?;
    let mut config = prost_build::Config::new();
    config.out_dir(&tmp);
    if btree {
        config.btree_map(["."]);
    }
    config.compile_fds(fds)?;
    let mut files: Vec<_> = std::fs::read_dir(&tmp)?.collect::<Result<_, _>>()?;
    let [file] = &mut files[..] else {
        return Err(format!("expected one generated file, got {}", files.len()).into());
    };
    std::fs::copy(file.path(), out)?;
    std::fs::remove_dir_all(&tmp)?;
    Ok(())
}
