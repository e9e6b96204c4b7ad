#!/usr/bin/env bash
# Make a private CA and one certificate + key per role for Zenoh mutual TLS.
#
#   deploy/certs/make-certs.sh OUTDIR
#
# Writes OUTDIR/ca.pem + ca-key.pem (CA CN "teleop-ca-<random>": two CAs are never confused by name)
# and OUTDIR/<role>.pem + OUTDIR/<role>-key.pem for each role.
# The certificate common name (CN) is the role name: the router's access-control rules match on it.
#
# Environment:
#   ROLES        roles to issue (default: "router operator channel slave viewer")
#   EXTRA_SANS   extra subjectAltNames, comma separated, e.g. "IP:10.77.0.1,DNS:robot.lab"
#                (every certificate gets DNS:localhost, IP:127.0.0.1, IP:::1 and DNS:teleop-<role>;
#                a client that connects to tls/HOST:PORT checks HOST against the listener's SANs)
#   EXTRA_SANS_<role>  extra subjectAltNames for one role only, e.g. EXTRA_SANS_router="IP:192.0.2.10"
#   DAYS         validity in days (default 825)
#   START_DATE, END_DATE  explicit validity (YYYYMMDDHHMMSSZ), overrides DAYS; for tests that need
#                an expired or not-yet-valid certificate
#   CA_DIR       reuse an existing CA (ca.pem + ca-key.pem) from this folder instead of making one
#   KEEP_CA=1    keep an existing OUTDIR/ca.pem instead of replacing it (issuing more roles later)
set -euo pipefail

out=${1:?usage: make-certs.sh OUTDIR}
roles=${ROLES:-router operator channel slave viewer}
days=${DAYS:-825}
base_sans="DNS:localhost,IP:127.0.0.1,IP:::1"
if [[ -n "${EXTRA_SANS:-}" ]]; then base_sans="$base_sans,$EXTRA_SANS"; fi

command -v openssl >/dev/null || { echo "make-certs.sh: openssl not found (apt-get install openssl)" >&2; exit 1; }
mkdir -p "$out"
out=$(cd "$out" && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

if [[ -n "${CA_DIR:-}" ]]; then
    cp "$CA_DIR/ca.pem" "$CA_DIR/ca-key.pem" "$out/" 2>/dev/null || [[ "$CA_DIR" -ef "$out" ]]
elif [[ "${KEEP_CA:-0}" == 1 && -f "$out/ca.pem" && -f "$out/ca-key.pem" ]]; then
    :
else
    # EC P-256: accepted by rustls (Zenoh) and by OpenSSL/Python ssl.
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/ca-key.pem" 2>/dev/null
    openssl req -x509 -new -key "$out/ca-key.pem" -sha256 -days 3650 -subj "/CN=teleop-ca-$(openssl rand -hex 4)" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -addext "subjectKeyIdentifier=hash" \
        -out "$out/ca.pem"
fi
chmod 600 "$out/ca-key.pem"

# `openssl ca` (not `x509 -req`) because only it can set explicit start/end dates in OpenSSL 3.0.
cat > "$work/ca.cnf" <<CNF
[ca]
default_ca = teleop
[teleop]
dir = $work
database = $work/index.txt
new_certs_dir = $work
serial = $work/serial
default_md = sha256
policy = anything
copy_extensions = none
unique_subject = no
[anything]
commonName = supplied
[leaf]
basicConstraints = critical,CA:FALSE
keyUsage = critical,digitalSignature,keyEncipherment
extendedKeyUsage = serverAuth,clientAuth
subjectKeyIdentifier = hash
authorityKeyIdentifier = keyid
subjectAltName = \$ENV::LEAF_SANS
CNF
: > "$work/index.txt"
openssl rand -hex 16 > "$work/serial"

if [[ -n "${START_DATE:-}" || -n "${END_DATE:-}" ]]; then
    validity=(-startdate "${START_DATE:-$(date -u +%Y%m%d%H%M%SZ)}" -enddate "${END_DATE:?END_DATE needed with START_DATE}")
else
    validity=(-days "$days")
fi

for role in $roles; do
    sans="$base_sans,DNS:teleop-$role"
    per_role="EXTRA_SANS_$role"
    if [[ -n "${!per_role:-}" ]]; then sans="$sans,${!per_role}"; fi
    export LEAF_SANS="$sans"
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/$role-key.pem" 2>/dev/null
    chmod 600 "$out/$role-key.pem"
    openssl req -new -key "$out/$role-key.pem" -subj "/CN=$role" -out "$work/$role.csr"
    openssl ca -batch -config "$work/ca.cnf" -extensions leaf -notext "${validity[@]}" \
        -cert "$out/ca.pem" -keyfile "$out/ca-key.pem" -in "$work/$role.csr" -out "$out/$role.pem" 2>/dev/null
    echo "issued $out/$role.pem (CN=$role, SAN=$sans)"
done
