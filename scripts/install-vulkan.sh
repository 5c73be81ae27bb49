#!/usr/bin/env bash
# Installs a Vulkan driver that SAPIEN (ManiSkill3) can render with on a CPU-only Debian 12:
# Mesa's lavapipe from bookworm-backports (Mesa 25; Debian 12's own Mesa 22.3 lacks the
# descriptor indexing SAPIEN needs). The backports suite is derived from the machine's own
# Debian source entry, so no mirror is hard-coded. Needs root. Idempotent.
set -euo pipefail
if [ "$(id -u)" != 0 ]; then
  echo "install-vulkan: run as root (sudo bash $0)" >&2
  exit 1
fi
. /etc/os-release
codename="${VERSION_CODENAME:-}"
if [ -z "$codename" ]; then
  echo "install-vulkan: cannot tell the Debian release from /etc/os-release" >&2
  exit 1
fi
target=/etc/apt/sources.list.d/qsgf-${codename}-backports.sources
if [ ! -f "$target" ]; then
  src=/etc/apt/sources.list.d/debian.sources
  if [ -f "$src" ]; then
    # The first deb822 stanza that lists "$codename" as a suite.
    uri=$(awk -v c="$codename" 'BEGIN{RS="";FS="\n"} $0 ~ "Suites:.*(^| )"c"( |$)" {for(i=1;i<=NF;i++) if ($i ~ /^URIs:/) {sub(/^URIs: */,"",$i); print $i; exit}}' "$src")
    key=$(awk -v c="$codename" 'BEGIN{RS="";FS="\n"} $0 ~ "Suites:.*(^| )"c"( |$)" {for(i=1;i<=NF;i++) if ($i ~ /^Signed-By:/) {sub(/^Signed-By: */,"",$i); print $i; exit}}' "$src")
  else
    uri=$(awk -v c="$codename" '$1=="deb" && $3==c {print $2; exit}' /etc/apt/sources.list)
    key=/usr/share/keyrings/debian-archive-keyring.gpg
  fi
  if [ -z "${uri:-}" ]; then
    echo "install-vulkan: found no Debian source entry for $codename to derive backports from" >&2
    exit 1
  fi
  printf 'Types: deb\nURIs: %s\nSuites: %s-backports\nComponents: main\nSigned-By: %s\n' "$uri" "$codename" "${key:-/usr/share/keyrings/debian-archive-keyring.gpg}" > "$target"
  echo "install-vulkan: added $target"
fi
apt-get update -q
apt-get install -y -q -t "${codename}-backports" mesa-vulkan-drivers libvulkan1
ls /usr/share/vulkan/icd.d/lvp_icd*.json
