//! `reverie bundle`: a relocatable folder a host project can vendor: the C headers,
//! `libreverie_c`, a pkg-config file, the planner plugins and the checkpoint's env plugin (with the
//! libraries they bring, such as libmujoco), and the checkpoint, all found relative to the folder.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;

use super::Cli;
use crate::checkpoint::{read_metadata, AGENT_FILE};
use crate::plugin::{Kind, Listed, Manifest};
use crate::train::Config;

/// The headers this binary was built with, so the bundle's match its libraries.
const HEADERS: [(&str, &str); 2] = [
    (
        "reverie.h",
        include_str!(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../sdk/include/reverie.h"
        )),
    ),
    (
        "reverie_agent.h",
        include_str!(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../sdk/include/reverie_agent.h"
        )),
    ),
];

/// The C library's name (`lib<name>.so`, `lib<name>.a`).
const CAPI: &str = "reverie_c";

#[derive(Args, Debug)]
pub(super) struct BundleArgs {
    /// A run folder (its newest checkpoint), a checkpoint folder or an agent.safetensors.
    #[arg(long)]
    checkpoint: PathBuf,
    /// The folder to write; it must not exist yet or be empty.
    #[arg(long)]
    out: PathBuf,
}

pub(super) fn run(cli: &Cli, args: &BundleArgs) -> Result<()> {
    let agent_file = crate::agent::resolve_checkpoint(&args.checkpoint)
        .map_err(|e| anyhow!("no such checkpoint: {e}"))?;
    let md = read_metadata(&agent_file)?;
    let cfg: Config = serde_json::from_str(
        md.get("config")
            .with_context(|| format!("{}: no `config` metadata", agent_file.display()))?,
    )
    .with_context(|| format!("{}: metadata `config` does not parse", agent_file.display()))?;
    let (env_id, env_config) = cfg.env_plugin()?;

    let registry = cli.registry()?;
    let searched = || {
        registry
            .search_path()
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(":")
    };
    let env = registry
        .listed()
        .iter()
        .find(|l| l.plugin.id == env_id)
        .ok_or_else(|| {
            anyhow!(
                "the env plugin {env_id} the checkpoint was trained on is not in the plugin \
                 search path ({}): build it (`cargo build --workspace`) or give its folder with \
                 --plugin-path",
                searched()
            )
        })?;
    let mut libraries: Vec<&Listed> = Vec::new();
    for l in registry
        .listed()
        .iter()
        .filter(|l| l.plugin.kind == Kind::Planner)
        .chain([env])
    {
        if !libraries.iter().any(|x| x.library == l.library) {
            libraries.push(l);
        }
    }

    let shared = beside_executable(&format!("lib{CAPI}.{}", std::env::consts::DLL_EXTENSION))
        .with_context(|| {
            format!(
                "lib{CAPI}.{} is not built beside the reverie executable: build it with \
                 `cargo build -p reverie-capi`",
                std::env::consts::DLL_EXTENSION
            )
        })?;
    let archive = beside_executable(&format!("lib{CAPI}.a"));

    let out = &args.out;
    if std::fs::read_dir(out).is_ok_and(|mut d| d.next().is_some()) {
        bail!(
            "{} exists and is not empty: remove it or give another --out",
            out.display()
        );
    }
    let dir = |sub: &str| -> Result<PathBuf> {
        let d = out.join(sub);
        std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
        Ok(d)
    };
    let copy = |from: &Path, to_dir: &Path| -> Result<()> {
        let to = to_dir.join(from.file_name().expect("a file"));
        std::fs::copy(from, &to)
            .with_context(|| format!("copying {} to {}", from.display(), to.display()))?;
        Ok(())
    };
    let write = |path: PathBuf, text: &str| {
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))
    };

    let include = dir("include")?;
    for (name, text) in HEADERS {
        write(include.join(name), text)?;
    }
    let lib = dir("lib")?;
    copy(&shared, &lib)?;
    if let Some(a) = &archive {
        copy(a, &lib)?;
    }
    write(dir("lib/pkgconfig")?.join("reverie.pc"), &pkg_config())?;

    let plugins = dir("plugins")?;
    let mut notes: Vec<String> = Vec::new();
    let mut brought: Vec<String> = Vec::new();
    for l in &libraries {
        copy(&l.library, &plugins)?;
        copy(&Manifest::path_for_library(&l.library), &plugins)?;
        let name = l.library.file_name().expect("a file").to_string_lossy();
        let dynamic = Dynamic::read(&l.library)?;
        for dep in dynamic.shipped(&l.library) {
            let dep_name = dep
                .file_name()
                .expect("a file")
                .to_string_lossy()
                .into_owned();
            if !brought.contains(&dep_name) {
                copy(&dep, &plugins)?;
                brought.push(dep_name.clone());
            }
            if !dynamic.runpath().any(is_origin) {
                notes.push(format!(
                    "plugins/{name} needs {dep_name}, but its RUNPATH does not include $ORIGIN, \
                     so it does not find the copy beside it: start the host with \
                     LD_LIBRARY_PATH=<this folder>/plugins"
                ));
            }
        }
    }
    for n in &notes {
        eprintln!("warning: {n}");
    }

    let checkpoint = dir("checkpoint")?;
    std::fs::copy(&agent_file, checkpoint.join(AGENT_FILE))
        .with_context(|| format!("copying {}", agent_file.display()))?;

    let listing = |title: &str, names: Vec<String>| format!("{title}: {}\n", names.join(", "));
    let mut readme = README.replace("{env_id}", &env_id);
    readme = readme.replace("{env_config}", &env_config.trim().replace('\n', "\n    "));
    readme.push_str(&listing(
        "\nPlugins",
        libraries.iter().map(|l| l.plugin.id.clone()).collect(),
    ));
    if !brought.is_empty() {
        readme.push_str(&listing("Libraries the plugins need", brought));
    }
    for n in &notes {
        readme.push_str(&format!("Note: {n}.\n"));
    }
    write(out.join("README.txt"), &readme)?;
    println!(
        "bundled {} with {} plugin libraries into {}",
        agent_file.display(),
        libraries.len(),
        out.display()
    );
    Ok(())
}

/// `name` in the running executable's folder, or its parent when that is cargo's `deps/`.
fn beside_executable(name: &str) -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let dir = exe.parent()?.to_path_buf();
    let up = dir
        .parent()
        .filter(|_| dir.ends_with("deps"))
        .map(Path::to_path_buf);
    std::iter::once(dir)
        .chain(up)
        .map(|d| d.join(name))
        .find(|p| p.is_file())
}

fn pkg_config() -> String {
    format!(
        "prefix=${{pcfiledir}}/../..\nincludedir=${{prefix}}/include\nlibdir=${{prefix}}/lib\n\n\
         Name: reverie\nDescription: reverie's step API in C (libreverie_c)\nVersion: {}\n\
         Cflags: -I${{includedir}}\n\
         Libs: -L${{libdir}} -l{CAPI} -Wl,-rpath,${{libdir}} -ldl -lm -lpthread\n",
        env!("CARGO_PKG_VERSION")
    )
}

const README: &str = "\
A reverie bundle: everything here is found relative to this folder, so it may be moved or vendored.

  include/      reverie.h (the plugin ABI), reverie_agent.h (the step API in C)
  lib/          libreverie_c.so (and libreverie_c.a when it was built), pkgconfig/reverie.pc
  plugins/      planner plugins and the env plugin, each lib<name>.so beside lib<name>.plugin.toml
  checkpoint/   agent.safetensors, trained on {env_id} with the env config
    {env_config}

Compile a host (examples/c/host.c in the reverie repository is one):

  cc -std=c11 my_host.c -o my_host \\
     $(PKG_CONFIG_PATH=<this folder>/lib/pkgconfig pkg-config --cflags --libs reverie)

reverie.pc takes its prefix from its own location (${pcfiledir}), so it works wherever the folder is.
The rpath it gives the host is the absolute path of lib/ at compile time: move the folder after
compiling and the host no longer finds libreverie_c.so (recompile, or set LD_LIBRARY_PATH).

libreverie_c.so looks for plugins in ../plugins relative to itself (after options.plugin_path,
REVERIE_PLUGIN_PATH and the host executable's folder), so rv_agent_open finds the planners here with
no configuration. Linked statically (libreverie_c.a, add -lpthread -ldl -lm), the runtime is part of
the host executable: its ../plugins is then relative to the executable, or set options.plugin_path.
A host loads the env plugin itself (dlopen of plugins/lib<name>.so).
";

/// Whether a RUNPATH entry names the object's own folder.
fn is_origin(entry: &str) -> bool {
    matches!(
        entry.trim_end_matches('/'),
        "$ORIGIN" | "${ORIGIN}" | "$ORIGIN/." | "${ORIGIN}/."
    )
}

/// What a shared object's dynamic section says about its dependencies.
struct Dynamic {
    needed: Vec<String>,
    runpath: Option<String>,
}

impl Dynamic {
    /// The RUNPATH (or, without one, RPATH) entries.
    fn runpath(&self) -> impl Iterator<Item = &str> {
        self.runpath
            .iter()
            .flat_map(|r| r.split(':'))
            .filter(|e| !e.is_empty())
    }

    /// The needed libraries of the object at `lib` that its own RUNPATH provides, `$ORIGIN`
    /// resolved: the non-system libraries built or shipped with it (libmujoco for the dmc plugin).
    fn shipped(&self, lib: &Path) -> Vec<PathBuf> {
        let origin = lib.parent().unwrap_or(Path::new("."));
        let dirs: Vec<PathBuf> = self
            .runpath()
            .map(|e| {
                let e = e.replace("${ORIGIN}", "$ORIGIN");
                match e.strip_prefix("$ORIGIN") {
                    Some(rest) => origin.join(rest.trim_start_matches('/')),
                    None => PathBuf::from(e),
                }
            })
            .collect();
        self.needed
            .iter()
            .filter_map(|n| dirs.iter().map(|dir| dir.join(n)).find(|p| p.is_file()))
            .collect()
    }

    /// Reads an ELF64 little-endian object's `PT_DYNAMIC` segment: `DT_NEEDED`, and `DT_RUNPATH`
    /// (or `DT_RPATH` without one), as strings of its `DT_STRTAB`.
    fn read(path: &Path) -> Result<Dynamic> {
        let b = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        let bad = || anyhow!("{}: not an ELF64 little-endian object", path.display());
        if b.get(..6) != Some(b"\x7fELF\x02\x01".as_slice()) {
            return Err(bad());
        }
        let int = |at: u64, n: usize| -> Option<u64> {
            let s = b.get(usize::try_from(at).ok()?..)?.get(..n)?;
            Some(s.iter().rev().fold(0u64, |v, &x| (v << 8) | u64::from(x)))
        };
        let (phoff, phentsize, phnum) = (
            int(0x20, 8).ok_or_else(bad)?,
            int(0x36, 2).ok_or_else(bad)?,
            int(0x38, 2).ok_or_else(bad)?,
        );
        // (p_type, p_offset, p_vaddr, p_filesz) of each program header.
        let headers: Vec<(u64, u64, u64, u64)> = (0..phnum)
            .map(|i| {
                let h = phoff + i * phentsize;
                Some((int(h, 4)?, int(h + 8, 8)?, int(h + 16, 8)?, int(h + 32, 8)?))
            })
            .collect::<Option<_>>()
            .ok_or_else(bad)?;
        let Some(&(_, dyn_off, _, dyn_size)) = headers.iter().find(|h| h.0 == 2) else {
            return Ok(Dynamic {
                needed: Vec::new(),
                runpath: None,
            }); // PT_DYNAMIC absent: a static object needs nothing
        };
        let (mut needed, mut strtab, mut runpath, mut rpath) = (Vec::new(), None, None, None);
        for at in (dyn_off..dyn_off + dyn_size).step_by(16) {
            let (tag, val) = (int(at, 8).ok_or_else(bad)?, int(at + 8, 8).ok_or_else(bad)?);
            match tag {
                0 => break, // DT_NULL
                1 => needed.push(val),
                5 => strtab = Some(val),
                15 => rpath = Some(val),
                29 => runpath = Some(val),
                _ => {}
            }
        }
        // DT_STRTAB is an address: the PT_LOAD segment holding it maps it to a file offset.
        let strtab = strtab.ok_or_else(bad)?;
        let strtab = headers
            .iter()
            .find(|h| h.0 == 1 && h.2 <= strtab && strtab < h.2 + h.3)
            .map(|h| strtab - h.2 + h.1)
            .ok_or_else(bad)?;
        let string = |off: u64| -> Result<String> {
            let start = usize::try_from(strtab + off)?;
            let s = b.get(start..).ok_or_else(bad)?;
            let end = s.iter().position(|&c| c == 0).ok_or_else(bad)?;
            Ok(String::from_utf8_lossy(&s[..end]).into_owned())
        };
        Ok(Dynamic {
            needed: needed.into_iter().map(string).collect::<Result<_>>()?,
            runpath: runpath.or(rpath).map(string).transpose()?,
        })
    }
}
