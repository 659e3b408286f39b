#!/usr/bin/env bash
# Packs every crate of the workspace and builds each from its packaged files
# (`cargo package --workspace`). Cargo unpacks the packaged workspace crates into
# CARGO_HOME/registry/src/-<hash>/ (a registry of its own, named by the target dir's path) and
# reuses an unpacked crate of the same name and version without looking at its contents, so
# a second check with the same version would build the first check's sources. Those
# unpacked copies are removed first, and so are the dev-profile builds of the ddn crates
# (cargo takes a registry crate's build as final too; nothing else here builds in dev).
set -euo pipefail
cd "$(dirname "$0")/.."

cargo_home="${CARGO_HOME:-$HOME/.cargo}"
target="${CARGO_TARGET_DIR:-target}"
rm -rf "$target/package"
for d in "$cargo_home"/registry/src/-* "$cargo_home"/registry/cache/-*; do
    [ -d "$d" ] || continue
    rm -rf "$d"/ddn-*
done
rm -rf "$target"/debug/.fingerprint/ddn-* "$target"/debug/deps/*ddn_* "$target"/debug/deps/ddn-* \
    "$target"/debug/build/ddn-*
cargo package --workspace --allow-dirty
