#!/usr/bin/env bash
# deploy/make-certs.sh DIR NAME... — a run's TLS material for mmrl-bridge: a CA of its own
# (DIR/ca.pem, DIR/ca.key) and, for each NAME (the hub and every actor host), a key and a
# certificate signed by it (DIR/NAME.pem, DIR/NAME.key), with NAME and, when NAME is an IP
# address, that address as subject alternative names. Give each host the CA certificate
# and its own pair (never the CA key):
#   mmrl-bridge hub  ... --tls-ca DIR/ca.pem --tls-cert DIR/hub.pem --tls-key DIR/hub.key
#   mmrl-bridge host ... --tls-ca DIR/ca.pem --tls-cert DIR/h1.pem  --tls-key DIR/h1.key
# Both sides then refuse a peer whose certificate this CA did not sign (mutual TLS).
# Needs openssl. Keys are written 0600. An existing CA in DIR is reused.
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: deploy/make-certs.sh DIR NAME..." >&2
  exit 2
fi
dir="$1"; shift
mkdir -p "$dir"
umask 077
if [ ! -f "$dir/ca.pem" ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 365 \
    -subj "/CN=mmrl run CA" -keyout "$dir/ca.key" -out "$dir/ca.pem" 2>/dev/null
fi
for name in "$@"; do
  if [[ "$name" =~ ^[0-9.]+$ ]]; then san="IP:$name"; else san="DNS:$name"; fi
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$name" \
    -keyout "$dir/$name.key" -out "$dir/$name.csr" 2>/dev/null
  printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\n' "$san" > "$dir/$name.ext"
  openssl x509 -req -in "$dir/$name.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" \
    -CAcreateserial -days 365 -extfile "$dir/$name.ext" -out "$dir/$name.pem" 2>/dev/null
  rm -f "$dir/$name.csr" "$dir/$name.ext"
  echo "$dir/$name.pem $dir/$name.key"
done
