#!/usr/bin/env bash
# Certificates for standstill's OPC UA server and its clients (docs/integration.md).
#
#   make-opcua-certs.sh [-o DIR] [-S NAME] [-H HOST]... [-c NAME]... [-u URI]
#                       [--days N] [--ca-days N] [--force]
#
#   -o DIR       output directory (default ./pki, as make-certs.sh); the OPC UA files go to
#                DIR/opcua/ (mode 0700), beside and apart from the Zenoh certificates
#   -S NAME      the server's application instance certificate, CN standstill-opcua-NAME,
#                URI SAN urn:standstill:opcua:NAME (the server's ApplicationUri: set
#                [opcua] application_uri to it, or instance = NAME), DNS localhost,
#                IP 127.0.0.1 and ::1 and every -H; serverAuth and clientAuth
#   -H HOST      one more SAN of the server certificate: a DNS name or an IP address
#                (repeatable; e.g. -H opcua.plant.local -H 10.0.0.5)
#   -c NAME      a client's certificate, CN standstill-opcua-client-NAME, URI SAN
#                urn:standstill:opcua:client:NAME (the client's ApplicationUri); usable as
#                its application instance certificate and as an X.509 user token
#   -u URI       the server certificate's URI SAN instead of urn:standstill:opcua:NAME
#   --days N     validity of the issued certificates (default 397)
#   --ca-days N  validity of a new CA (default 3650)
#   --force      re-issue certificates that already exist (rotation); never the CA
#
# OPC UA's Basic256Sha256 policy needs RSA keys (2048 to 4096 bits) signed with SHA-256, and
# application instance certificates with the key usages digitalSignature, nonRepudiation,
# keyEncipherment and dataEncipherment and a URI SAN equal to the ApplicationUri; the Zenoh
# certificates of make-certs.sh (ECDSA P-256) cannot serve, so this script keeps its own CA,
# DIR/opcua/ca.pem (.der) with DIR/opcua/ca-key.pem, created on the first run and reused.
# Each certificate is DIR/opcua/<server|client>-NAME.pem and .der, its key
# DIR/opcua/<...>-NAME-key.pem (RSA 2048, PKCS#8, mode 0600; certificates 0644). The server
# trusts ca.pem ([opcua] trust); give clients ca.pem to check the server. Keep ca-key.pem
# off the plant network.
set -euo pipefail

out=./pki
days=397
ca_days=3650
force=0
server=""
server_uri=""
hosts=()
clients=()

die() { echo "make-opcua-certs.sh: $*" >&2; exit 2; }
name_ok() { [[ "$1" =~ ^[A-Za-z0-9_-]{1,64}$ ]] || die "name '$1' must match [A-Za-z0-9_-]{1,64}"; }

while [ $# -gt 0 ]; do
  opt=$1
  case "$opt" in
    --force) force=1; shift; continue ;;
    -h|--help) sed -n '2,31p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    -o|-S|-H|-c|-u|--days|--ca-days) [ $# -ge 2 ] || die "$opt needs a value" ;;
    *) die "unknown argument '$opt' (see --help)" ;;
  esac
  val=$2
  shift 2
  case "$opt" in
    -o) out=$val ;;
    -S) name_ok "$val"; server=$val ;;
    -H) hosts+=("$val") ;;
    -c) name_ok "$val"; clients+=("$val") ;;
    -u) [[ "$val" =~ ^[A-Za-z][A-Za-z0-9+.-]*:[^[:space:],]+$ ]] || die "URI '$val' is not one"
        server_uri=$val ;;
    --days) days=$val ;;
    --ca-days) ca_days=$val ;;
  esac
done
[[ "$days" =~ ^[1-9][0-9]*$ && "$ca_days" =~ ^[1-9][0-9]*$ ]] || die "--days and --ca-days take a number"
[ ${#hosts[@]} -eq 0 ] || [ -n "$server" ] || die "-H needs -S NAME (the server certificate)"
[ -z "$server_uri" ] || [ -n "$server" ] || die "-u needs -S NAME (the server certificate)"
[ -n "$server" ] || [ ${#clients[@]} -gt 0 ] || die "nothing to issue: give -S NAME and/or -c NAME"
host_san="DNS:localhost,IP:127.0.0.1,IP:::1"
for h in "${hosts[@]}"; do
  if [[ "$h" =~ ^[0-9.]+$ || "$h" =~ ^[0-9A-Fa-f:]*:[0-9A-Fa-f:.]*$ ]]; then host_san="$host_san,IP:$h"
  elif [[ "$h" =~ ^[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?$ ]]; then host_san="$host_san,DNS:$h"
  else die "host '$h' is neither a DNS name nor an IP address"
  fi
done
command -v openssl >/dev/null || die "openssl not found"

umask 077
mkdir -p "$out/opcua"
chmod 0700 "$out/opcua"
dir=$out/opcua
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

new_key() {  # new_key FILE
  openssl genpkey -algorithm RSA -pkeyopt rsa_keygen_bits:2048 -out "$1" 2>/dev/null
  chmod 0600 "$1"
}

serial() { echo "0x$(openssl rand -hex 16)"; }

if [ ! -f "$dir/ca-key.pem" ] || [ ! -f "$dir/ca.pem" ]; then
  [ -e "$dir/ca-key.pem" ] || [ -e "$dir/ca.pem" ] && die "$dir holds only half a CA; remove it"
  new_key "$dir/ca-key.pem"
  cat >"$tmp/ca.cnf" <<'EOF'
[req]
distinguished_name = dn
[dn]
[v3_ca]
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
EOF
  openssl req -new -x509 -key "$dir/ca-key.pem" -sha256 -days "$ca_days" -set_serial "$(serial)" \
    -subj "/O=standstill/CN=standstill-opcua-ca-$(date -u +%Y%m%d%H%M%S)-$RANDOM" \
    -config "$tmp/ca.cnf" -extensions v3_ca -out "$dir/ca.pem"
  openssl x509 -in "$dir/ca.pem" -outform DER -out "$dir/ca.der"
  chmod 0644 "$dir/ca.pem" "$dir/ca.der"
  echo "CA        $dir/ca.pem"
fi

issue() {  # issue STEM CN EKU SAN
  local stem=$1 cn=$2 eku=$3 san=$4
  if [ -f "$dir/$stem.pem" ] && [ "$force" = 0 ]; then
    echo "exists    $dir/$stem.pem (--force re-issues it)"
    return
  fi
  {
    echo "[leaf]"
    echo "basicConstraints = critical, CA:FALSE"
    echo "keyUsage = critical, digitalSignature, nonRepudiation, keyEncipherment, dataEncipherment"
    echo "extendedKeyUsage = $eku"
    echo "subjectKeyIdentifier = hash"
    echo "authorityKeyIdentifier = keyid"
    echo "subjectAltName = $san"
  } >"$tmp/$stem.ext"
  new_key "$tmp/$stem-key.pem"
  openssl req -new -key "$tmp/$stem-key.pem" -subj "/O=standstill/CN=$cn" -out "$tmp/$stem.csr"
  openssl x509 -req -in "$tmp/$stem.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca-key.pem" \
    -set_serial "$(serial)" -sha256 -days "$days" \
    -extfile "$tmp/$stem.ext" -extensions leaf -out "$tmp/$stem.pem" 2>/dev/null
  openssl verify -CAfile "$dir/ca.pem" "$tmp/$stem.pem" >/dev/null
  openssl x509 -in "$tmp/$stem.pem" -outform DER -out "$tmp/$stem.der"
  chmod 0644 "$tmp/$stem.pem" "$tmp/$stem.der"
  mv -f "$tmp/$stem-key.pem" "$dir/$stem-key.pem"  # the key first: a pair is never half new
  mv -f "$tmp/$stem.der" "$dir/$stem.der"
  mv -f "$tmp/$stem.pem" "$dir/$stem.pem"
  echo "issued    $dir/$stem.pem  CN=$cn  ${san%%,*}"
}

if [ -n "$server" ]; then
  uri=${server_uri:-urn:standstill:opcua:$server}
  issue "server-$server" "standstill-opcua-$server" "serverAuth, clientAuth" "URI:$uri,$host_san"
fi
for c in "${clients[@]}"; do
  issue "client-$c" "standstill-opcua-client-$c" "clientAuth" "URI:urn:standstill:opcua:client:$c"
done
