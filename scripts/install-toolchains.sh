#!/usr/bin/env bash
# Install the cross toolchains and simulators that `penndyn latency` and the toolchain
# tests use (Debian/Ubuntu, apt-get): avr-gcc + avr-libc + simavr for the Arduino Mega;
# arm-none-eabi-gcc + QEMU (system and user mode) for the MKR1000, STM32F4 and Pi Zero;
# and the qemu-plugin.h header of the installed QEMU (Debian ships QEMU with plugin
# support but without the header): taken from Debian's source tarball of the same QEMU
# version, checked against its SHA-256. Idempotent; skips what is already there.
set -euo pipefail

SUDO=""
if [ "$(id -u)" -ne 0 ]; then
  if command -v sudo >/dev/null; then SUDO="sudo"; else
    echo "install-toolchains: need root (or sudo) for apt-get" >&2; exit 1; fi
fi

packages=(gcc-avr binutils-avr avr-libc simavr libsimavr-dev libelf-dev
          gcc-arm-none-eabi binutils-arm-none-eabi qemu-system-arm qemu-user xz-utils curl)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ "${#missing[@]}" -gt 0 ]; then
  echo "install-toolchains: apt-get install ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends \
    "${missing[@]}" >/dev/null
fi

header=/usr/local/include/qemu-plugin.h
if [ ! -f "$header" ]; then
  version=$(dpkg-query -W -f='${Version}' qemu-system-arm)   # e.g. 1:7.2+dfsg-7+deb12u18
  upstream=${version#*:}; upstream=${upstream%%-*}              # 7.2+dfsg
  case "$upstream" in
    7.2+dfsg) sha=91aca71520040edc40b8d437aa3004dae614f58e286cf653ee8996c07af2962f ;;
    *) echo "install-toolchains: no known checksum for QEMU $upstream's source;" \
            "set QEMU_PLUGIN_INCLUDE to a folder with its qemu-plugin.h" >&2; exit 1 ;;
  esac
  tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
  url="http://deb.debian.org/debian/pool/main/q/qemu/qemu_${upstream}.orig.tar.xz"
  echo "install-toolchains: fetching qemu-plugin.h from $url"
  curl -fsSL -o "$tmp/qemu.tar.xz" "$url"
  echo "$sha  $tmp/qemu.tar.xz" | sha256sum -c --quiet -
  tar -xJf "$tmp/qemu.tar.xz" -C "$tmp" --wildcards '*/include/qemu/qemu-plugin.h'
  $SUDO install -D -m 644 "$tmp"/*/include/qemu/qemu-plugin.h "$header"
fi
echo "install-toolchains: avr-gcc $(avr-gcc -dumpversion), arm-none-eabi-gcc" \
     "$(arm-none-eabi-gcc -dumpversion), $(qemu-system-arm --version | head -1), simavr ok"
