# Sourced by prebuild_cuda.sh and device_run.sh: one hash of everything the compiled module is
# built from (run in the repo root), so that a prebuilt module is used only for the same sources.
nbf_source_hash() {
  { cat setup.py; find csrc -type f \( -name '*.cu' -o -name '*.cuh' -o -name '*.cpp' -o -name '*.h' -o -name '*.json' \) \
      | LC_ALL=C sort | while read -r f; do echo "== $f"; cat "$f"; done; } | sha256sum | cut -c1-64
}
