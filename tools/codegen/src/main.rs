//! `trellis-codegen PROTO OUT.rs`: compiles one `.proto` file with protox (a protobuf
//! compiler in pure Rust) and writes the prost types of its package to `OUT.rs`.
//! Run through `scripts/codegen.sh`, which prepares the inputs; never by hand.

use std::path::Path;
use std::process::ExitCode;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [proto, out] = &args[..] else {
        eprintln!("usage: trellis-codegen PROTO OUT.rs");
        return ExitCode::from(2);
    };
    match generate(Path::new(proto), Path::new(out)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(1)
        }
    }
}

fn generate(proto: &Path, out: &Path) -> Result<(), Box<dyn std::error::Error>> {
    let dir = proto.parent().ok_or("the .proto path has no folder")?;
    let fds = protox::compile([proto], [dir])?;
    let tmp = std::env::temp_dir().join(format!("trellis-codegen-{}", std::process::id()));
    std::fs::create_dir_all(&tmp)?;
    prost_build::Config::new()
        .out_dir(&tmp)
        .compile_fds(fds)?;
    let mut files: Vec<_> = std::fs::read_dir(&tmp)?.collect::<Result<_, _>>()?;
    let [file] = &mut files[..] else {
        return Err(format!("expected one generated file, got {}", files.len()).into());
    };
    std::fs::copy(file.path(), out)?;
    std::fs::remove_dir_all(&tmp)?;
    Ok(())
}
