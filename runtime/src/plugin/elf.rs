//! Whether a shared library exports a symbol, read from its ELF dynamic symbol table without
//! loading it (listing runs no plugin code): `reverie plugins list` names a library without a
//! manifest only when it exports `rv_plugin_entry`, so the project's own non-plugin libraries
//! (`libreverie_c.so`, the Python extension) get no advice to `reverie plugins add` them.
//!
//! Only what that needs is read: the ELF header (32 or 64-bit, either byte order), the section
//! headers, the `SHT_DYNSYM` table and the string table its `sh_link` names. A symbol counts as
//! exported when it is defined (`st_shndx` ≠ `SHN_UNDEF`), global, weak or GNU-unique, and of
//! default or protected visibility.

use std::fs::File;
use std::io::{self, Read, Seek, SeekFrom};
use std::path::Path;

const SHT_DYNSYM: u32 = 11;
const SHN_UNDEF: u16 = 0;
const STB_GLOBAL: u8 = 1;
const STB_WEAK: u8 = 2;
const STB_GNU_UNIQUE: u8 = 10;
const STV_DEFAULT: u8 = 0;
const STV_PROTECTED: u8 = 3;
/// The most bytes read for one table: far above any real library's dynamic symbols, a bound on
/// what a corrupt header can make this allocate.
const MAX_TABLE: u64 = 256 << 20;

/// Whether the ELF file at `path` exports `symbol`; `Ok(None)` when it is not an ELF file. A
/// truncated or inconsistent ELF file is an `InvalidData` error.
pub fn exports(path: &Path, symbol: &str) -> io::Result<Option<bool>> {
    let mut f = File::open(path)?;
    let mut ident = [0u8; 16];
    match f.read_exact(&mut ident) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e),
    }
    if ident[..4] != *b"\x7fELF" {
        return Ok(None);
    }
    let wide = match ident[4] {
        1 => false,
        2 => true,
        c => return Err(bad(format!("ELF class {c}"))),
    };
    let e = Endian(match ident[5] {
        1 => false,
        2 => true,
        d => return Err(bad(format!("ELF data encoding {d}"))),
    });
    let header = read_at(&mut f, 0, if wide { 64 } else { 52 })?;
    let (shoff, shentsize, shnum) = if wide {
        (
            e.u64(&header, 0x28),
            e.u16(&header, 0x3a),
            e.u16(&header, 0x3c),
        )
    } else {
        (
            e.u32(&header, 0x20) as u64,
            e.u16(&header, 0x2e),
            e.u16(&header, 0x30),
        )
    };
    if shoff == 0 {
        return Ok(Some(false)); // no section headers: nothing to read symbols from
    }
    let shentsize = shentsize as u64;
    if shentsize < if wide { 64 } else { 40 } {
        return Err(bad(format!("section header size {shentsize}")));
    }
    let section = |f: &mut File, i: u64| -> io::Result<Section> {
        let h = read_at(f, shoff + i * shentsize, shentsize)?;
        Ok(if wide {
            Section {
                kind: e.u32(&h, 4),
                offset: e.u64(&h, 24),
                size: e.u64(&h, 32),
                link: e.u32(&h, 40),
                entsize: e.u64(&h, 56),
            }
        } else {
            Section {
                kind: e.u32(&h, 4),
                offset: e.u32(&h, 16) as u64,
                size: e.u32(&h, 20) as u64,
                link: e.u32(&h, 24),
                entsize: e.u32(&h, 36) as u64,
            }
        })
    };
    // Past 0xff00 sections the count is section 0's size (extended numbering).
    let count = match shnum {
        0 => section(&mut f, 0)?.size,
        n => n as u64,
    };
    let sym_size = if wide { 24 } else { 16 };
    for i in 0..count.min(1 << 16) {
        let s = section(&mut f, i)?;
        if s.kind != SHT_DYNSYM {
            continue;
        }
        if s.entsize != 0 && s.entsize < sym_size {
            return Err(bad(format!("dynamic symbol size {}", s.entsize)));
        }
        let entsize = if s.entsize == 0 { sym_size } else { s.entsize };
        let strtab = section(&mut f, s.link as u64)?;
        let names = read_at(&mut f, strtab.offset, strtab.size)?;
        let syms = read_at(&mut f, s.offset, s.size)?;
        for sym in syms.chunks_exact(entsize as usize) {
            let (name, info, other, shndx) = if wide {
                (e.u32(sym, 0), sym[4], sym[5], e.u16(sym, 6))
            } else {
                (e.u32(sym, 0), sym[12], sym[13], e.u16(sym, 14))
            };
            let bind = info >> 4;
            let visible = matches!(other & 3, STV_DEFAULT | STV_PROTECTED);
            let global = matches!(bind, STB_GLOBAL | STB_WEAK | STB_GNU_UNIQUE);
            if shndx == SHN_UNDEF || !global || !visible {
                continue;
            }
            if name_at(&names, name as usize) == Some(symbol.as_bytes()) {
                return Ok(Some(true));
            }
        }
        return Ok(Some(false));
    }
    Ok(Some(false))
}

struct Section {
    kind: u32,
    offset: u64,
    size: u64,
    link: u32,
    entsize: u64,
}

#[derive(Clone, Copy)]
struct Endian(bool);

impl Endian {
    fn u16(self, b: &[u8], at: usize) -> u16 {
        let x = [b[at], b[at + 1]];
        if self.0 {
            u16::from_be_bytes(x)
        } else {
            u16::from_le_bytes(x)
        }
    }
    fn u32(self, b: &[u8], at: usize) -> u32 {
        let x = b[at..at + 4].try_into().expect("4 bytes");
        if self.0 {
            u32::from_be_bytes(x)
        } else {
            u32::from_le_bytes(x)
        }
    }
    fn u64(self, b: &[u8], at: usize) -> u64 {
        let x = b[at..at + 8].try_into().expect("8 bytes");
        if self.0 {
            u64::from_be_bytes(x)
        } else {
            u64::from_le_bytes(x)
        }
    }
}

/// The NUL-terminated name at `at` in a string table.
fn name_at(table: &[u8], at: usize) -> Option<&[u8]> {
    let rest = table.get(at..)?;
    let end = rest.iter().position(|&c| c == 0)?;
    Some(&rest[..end])
}

fn read_at(f: &mut File, offset: u64, len: u64) -> io::Result<Vec<u8>> {
    if len > MAX_TABLE {
        return Err(bad(format!("a table of {len} bytes")));
    }
    f.seek(SeekFrom::Start(offset))?;
    let mut buf = vec![0u8; len as usize];
    f.read_exact(&mut buf).map_err(|e| match e.kind() {
        io::ErrorKind::UnexpectedEof => bad(format!("{len} bytes at {offset} past the end")),
        _ => e,
    })?;
    Ok(buf)
}

fn bad(what: String) -> io::Error {
    io::Error::new(
        io::ErrorKind::InvalidData,
        format!("malformed ELF file: {what}"),
    )
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::process::Command;

    /// Compiles C source `src` into the shared library `dir/name`.
    pub(crate) fn shared_library(dir: &Path, name: &str, src: &str) -> std::path::PathBuf {
        let c = dir.join(format!("{name}.c"));
        std::fs::write(&c, src).unwrap();
        let out = dir.join(name);
        let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
        let status = Command::new(&cc)
            .args(["-shared", "-fPIC", "-O1", "-o"])
            .arg(&out)
            .arg(&c)
            .status()
            .unwrap_or_else(|e| panic!("cannot run `{cc}`: {e}"));
        assert!(status.success(), "{cc} failed on {}", c.display());
        out
    }

    /// A defined, exported `rv_plugin_entry` is found; one that is only referenced, hidden or
    /// static is not; other files are not ELF.
    #[test]
    fn finds_only_a_defined_exported_symbol() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let plugin = shared_library(
            d,
            "libplugin.so",
            "const void *rv_plugin_entry(unsigned v, unsigned *o) { (void)v; (void)o; return 0; }\n",
        );
        assert_eq!(exports(&plugin, "rv_plugin_entry").unwrap(), Some(true));
        assert_eq!(exports(&plugin, "rv_plugin").unwrap(), Some(false));
        assert_eq!(exports(&plugin, "rv_plugin_entry_").unwrap(), Some(false));
        let cases = [
            (
                "libuses.so",
                "extern int rv_plugin_entry(void);\nint call(void) { return rv_plugin_entry(); }\n",
            ),
            (
                "libhidden.so",
                "__attribute__((visibility(\"hidden\"))) int rv_plugin_entry(void) { return 1; }\n\
                 int other(void) { return rv_plugin_entry(); }\n",
            ),
            ("libother.so", "int something_else(void) { return 2; }\n"),
        ];
        for (name, src) in cases {
            let lib = shared_library(d, name, src);
            assert_eq!(
                exports(&lib, "rv_plugin_entry").unwrap(),
                Some(false),
                "{name}"
            );
        }
        let text = d.join("libtext.so");
        std::fs::write(&text, "INPUT(-lfoo)\n").unwrap();
        assert_eq!(exports(&text, "rv_plugin_entry").unwrap(), None);
        std::fs::write(&text, "").unwrap();
        assert_eq!(exports(&text, "rv_plugin_entry").unwrap(), None);
        // An ELF file cut short is an error, not a panic.
        let bytes = std::fs::read(&plugin).unwrap();
        std::fs::write(&text, &bytes[..100]).unwrap();
        let e = exports(&text, "rv_plugin_entry").unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::InvalidData, "{e}");
    }
}
