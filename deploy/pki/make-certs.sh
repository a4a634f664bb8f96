#!/usr/bin/env bash
# Certificates for standstill's Zenoh deployment (docs/operations.md, docs/security.md).
#
#   make-certs.sh [-o DIR] [-r NAME] [-H HOST]... [-s INSTANCE]... [-a NAME]...
#                 [-p NAME]... [-n CN]... [--days N] [--ca-days N] [--force]
#
#   -o DIR       output directory (default ./pki); created with mode 0700
#   -r NAME      issue the router's certificate, CN standstill-router-NAME, with SANs
#                localhost, 127.0.0.1, ::1 and every -H; serverAuth and clientAuth
#                (clientAuth for router-to-router links)
#   -H HOST      one more SAN of the router certificate: a DNS name or an IP address
#                (repeatable; e.g. -H zenohd.plant.local -H 10.0.0.5)
#   -s INSTANCE  a service instance's client certificate, CN standstill-service-INSTANCE
#   -a NAME      an adapter's client certificate,          CN standstill-adapter-NAME
#   -p NAME      an operator's client certificate,         CN standstill-operator-NAME
#   -n CN        a client certificate with exactly this CN (tests, other tools)
#   --days N     validity of the issued certificates (default 397)
#   --ca-days N  validity of a new CA (default 3650)
#   --force      re-issue certificates that already exist (rotation); never the CA
#   --peer       the -s/-a/-p/-n certificates may also serve TLS (serverAuth, with the
#                SANs localhost, 127.0.0.1, ::1 and every -H): peer mode without a
#                router, where a service or an adapter listens (zenoh/peer-tls.json5)
#
# The CA (DIR/ca.crt, DIR/ca.key) is created on the first run and reused afterwards, so
# certificates can be added or rotated without redistributing ca.crt. Each certificate
# is DIR/<role>-<name>.crt with its key DIR/<role>-<name>.key (router-NAME, service-...,
# adapter-..., operator-...; -n CN gives DIR/<CN>.crt). Keys are ECDSA P-256, PKCS#8,
# mode 0600; certificates mode 0644. Keep ca.key off the plant network.
set -euo pipefail

out=./pki
days=397
ca_days=3650
force=0
peer=0
router=""
hosts=()
clients=()  # "file-stem:CN"

die() { echo "make-certs.sh: $*" >&2; exit 2; }
name_ok() { [[ "$1" =~ ^[A-Za-z0-9_-]{1,64}$ ]] || die "name '$1' must match [A-Za-z0-9_-]{1,64}"; }

while [ $# -gt 0 ]; do
  opt=$1
  case "$opt" in
    --force) force=1; shift; continue ;;
    --peer) peer=1; shift; continue ;;
    -h|--help) sed -n '2,28p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    -o|-r|-H|-s|-a|-p|-n|--days|--ca-days) [ $# -ge 2 ] || die "$opt needs a value" ;;
    *) die "unknown argument '$opt' (see --help)" ;;
  esac
  val=$2
  shift 2
  case "$opt" in
    -o) out=$val ;;
    -r) name_ok "$val"; router=$val ;;
    -H) hosts+=("$val") ;;
    -s) name_ok "$val"; clients+=("service-$val:standstill-service-$val") ;;
    -a) name_ok "$val"; clients+=("adapter-$val:standstill-adapter-$val") ;;
    -p) name_ok "$val"; clients+=("operator-$val:standstill-operator-$val") ;;
    -n) [[ "$val" =~ ^[A-Za-z0-9_.-]{1,64}$ ]] || die "CN '$val' must match [A-Za-z0-9_.-]{1,64}"
        clients+=("$val:$val") ;;
    --days) days=$val ;;
    --ca-days) ca_days=$val ;;
  esac
done
[[ "$days" =~ ^[1-9][0-9]*$ && "$ca_days" =~ ^[1-9][0-9]*$ ]] || die "--days and --ca-days take a number"
[ ${#hosts[@]} -eq 0 ] || [ -n "$router" ] || [ "$peer" = 1 ] \
  || die "-H needs -r NAME (the router certificate) or --peer"
san="DNS:localhost,IP:127.0.0.1,IP:::1"
for h in "${hosts[@]}"; do
  if [[ "$h" =~ ^[0-9.]+$ || "$h" =~ ^[0-9A-Fa-f:]*:[0-9A-Fa-f:.]*$ ]]; then san="$san,IP:$h"
  elif [[ "$h" =~ ^[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?$ ]]; then san="$san,DNS:$h"
  else die "host '$h' is neither a DNS name nor an IP address"
  fi
done
command -v openssl >/dev/null || die "openssl not found"

umask 077
mkdir -p "$out"
chmod 0700 "$out"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

new_key() {  # new_key FILE
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
  chmod 0600 "$1"
}

serial() { echo "0x$(openssl rand -hex 16)"; }

if [ ! -f "$out/ca.key" ] || [ ! -f "$out/ca.crt" ]; then
  [ -e "$out/ca.key" ] || [ -e "$out/ca.crt" ] && die "$out holds only half a CA; remove it"
  new_key "$out/ca.key"
  cat >"$tmp/ca.cnf" <<'EOF'
[req]
distinguished_name = dn
[dn]
[v3_ca]
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
EOF
  openssl req -new -x509 -key "$out/ca.key" -sha256 -days "$ca_days" -set_serial "$(serial)" \
    -subj "/O=standstill/CN=standstill-ca-$(date -u +%Y%m%d%H%M%S)-$RANDOM" \
    -config "$tmp/ca.cnf" -extensions v3_ca -out "$out/ca.crt"
  chmod 0644 "$out/ca.crt"
  echo "CA        $out/ca.crt"
fi

issue() {  # issue STEM CN EKU [SAN]
  local stem=$1 cn=$2 eku=$3 san=${4:-}
  if [ -f "$out/$stem.crt" ] && [ "$force" = 0 ]; then
    echo "exists    $out/$stem.crt (--force re-issues it)"
    return
  fi
  {
    echo "[leaf]"
    echo "basicConstraints = critical, CA:FALSE"
    echo "keyUsage = critical, digitalSignature"
    echo "extendedKeyUsage = $eku"
    echo "subjectKeyIdentifier = hash"
    echo "authorityKeyIdentifier = keyid"
    [ -n "$san" ] && echo "subjectAltName = $san"
  } >"$tmp/$stem.ext"
  new_key "$tmp/$stem.key"
  openssl req -new -key "$tmp/$stem.key" -subj "/O=standstill/CN=$cn" -out "$tmp/$stem.csr"
  openssl x509 -req -in "$tmp/$stem.csr" -CA "$out/ca.crt" -CAkey "$out/ca.key" \
    -set_serial "$(serial)" -sha256 -days "$days" \
    -extfile "$tmp/$stem.ext" -extensions leaf -out "$tmp/$stem.crt" 2>/dev/null
  openssl verify -CAfile "$out/ca.crt" "$tmp/$stem.crt" >/dev/null
  chmod 0644 "$tmp/$stem.crt"
  mv -f "$tmp/$stem.key" "$out/$stem.key"  # the key first: a pair is never half new
  mv -f "$tmp/$stem.crt" "$out/$stem.crt"
  echo "issued    $out/$stem.crt  CN=$cn"
}

if [ -n "$router" ]; then
  issue "router-$router" "standstill-router-$router" "serverAuth, clientAuth" "$san"
fi
for c in "${clients[@]}"; do
  if [ "$peer" = 1 ]; then
    issue "${c%%:*}" "${c#*:}" "serverAuth, clientAuth" "$san"
  else
    issue "${c%%:*}" "${c#*:}" "clientAuth"
  fi
done
