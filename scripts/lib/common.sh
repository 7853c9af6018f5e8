# Shell functions shared by scripts/setup and scripts/cross-aarch64 (sourced, not run).

# install_debian_packages PKG...: apt-get install those not installed yet (sudo unless root).
install_debian_packages() {
  local missing=() p sudo=""
  for p in "$@"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  ((${#missing[@]})) || return 0
  [ "$(id -u)" = 0 ] || sudo=sudo
  echo "installing Debian packages: ${missing[*]}" >&2
  $sudo apt-get update -q
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q --no-install-recommends "${missing[@]}"
}

# install_onnxruntime PIP VERSION PLATFORM SHA256 CACHE DEST: libonnxruntime.so.VERSION
# from the onnxruntime wheel for PLATFORM (e.g. manylinux_2_28_x86_64), checked against
# SHA256, kept in CACHE and copied to DEST/ (skipped when DEST already has it).
install_onnxruntime() {
  local pip=$1 version=$2 platform=$3 sha=$4 cache=$5 dest=$6
  local lib="libonnxruntime.so.$version"
  local cached="$cache/onnxruntime-$version-$platform/$lib"
  verify() { [ -f "$1" ] && echo "$sha  $1" | sha256sum -c --quiet - >/dev/null 2>&1; }
  verify "$dest/$lib" && return 0
  if ! verify "$cached"; then
    echo "fetching ONNX Runtime $version ($platform) from its PyPI wheel" >&2
    local tmp
    tmp=$(mktemp -d)
    "$pip" download -q --disable-pip-version-check --no-deps --only-binary=:all: \
      --platform "$platform" --python-version 3.11 -d "$tmp" "onnxruntime==$version"
    (cd "$tmp" && unzip -q -o ./*.whl "onnxruntime/capi/$lib")
    if ! verify "$tmp/onnxruntime/capi/$lib"; then
      echo "checksum mismatch for $lib ($platform) from the wheel; refusing to install it" >&2
      return 1
    fi
    mkdir -p "$(dirname "$cached")"
    mv "$tmp/onnxruntime/capi/$lib" "$cached"
    rm -rf "$tmp"
  fi
  mkdir -p "$dest"
  cp "$cached" "$dest/$lib"
}
