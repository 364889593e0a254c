#!/usr/bin/env bash
# Make a lab CA and the TLS certificates for Zenoh with mutual TLS (see README.md beside this file).
#
#   deploy/zenoh/tls/gen-certs.sh [OUT_DIR]         (default: deploy/zenoh/tls/certs)
#
# Environment: ROUTER_HOSTS  extra names/addresses the router is reached by, comma separated
#                            SAN entries (default "DNS:zenohd"; add e.g. "IP:192.0.2.10")
#              NAMES         client identities, one certificate each, CN = the name
#                            (default "robot oct camera inference gateway trials observer")
#              DAYS          validity (default 365)
# The router's certificate always also covers localhost and 127.0.0.1.  Keys are ECDSA P-256 in
# PKCS#8 and are written with mode 600; the CA key stays in OUT_DIR: move it off the lab network.
set -euo pipefail

OUT="${1:-$(dirname "$0")/certs}"
ROUTER_HOSTS="${ROUTER_HOSTS:-DNS:zenohd}"
NAMES="${NAMES:-robot oct camera inference gateway trials observer}"
DAYS="${DAYS:-365}"

command -v openssl >/dev/null || { echo "gen-certs.sh: openssl is required" >&2; exit 2; }
mkdir -p "$OUT"
cd "$OUT"
umask 077

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1.key" 2>/dev/null; }

if [ ! -f ca.pem ]; then
  key ca
  openssl req -x509 -new -key ca.key -out ca.pem -days "$DAYS" -subj "/CN=eyesurg-lab-ca" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign"
fi

issue() {  # name, subjectAltName, extendedKeyUsage
  key "$1"
  openssl req -new -key "$1.key" -out "$1.csr" -subj "/CN=$1"
  printf 'basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=%s\nsubjectAltName=%s\n' \
    "$3" "$2" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -out "$1.pem" -days "$DAYS" \
    -extfile "$1.ext" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}

issue router "${ROUTER_HOSTS},DNS:localhost,IP:127.0.0.1" "serverAuth,clientAuth"
for n in $NAMES; do
  issue "$n" "DNS:$n" "clientAuth"
done
chmod 644 ./*.pem
echo "certificates in $(pwd): ca.pem, router.{pem,key}$(for n in $NAMES; do printf ', %s.{pem,key}' "$n"; done)"
