#!/bin/sh
# Certificates for tail-serve with mutual TLS (docs/SERVING_SECURITY.md): one CA, one
# identity for the servers (CN tail-serve) and one for the robots (CN robot).
#   sh docs/zenoh/make-certs.sh certs/        -> certs/{ca,tail-serve,robot}.{pem,key}
# Keep ca.key off the robots; give each machine only its own key.
set -eu
out=${1:-certs}
days=${DAYS:-365}
mkdir -p "$out"
cd "$out"
openssl req -x509 -newkey rsa:2048 -nodes -days "$days" -subj "/CN=tail-ca" \
    -keyout ca.key -out ca.pem 2>/dev/null
for cn in tail-serve robot; do
    openssl req -newkey rsa:2048 -nodes -subj "/CN=$cn" -keyout "$cn.key" -out "$cn.csr" 2>/dev/null
    printf 'subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n' > "$cn.ext"
    openssl x509 -req -in "$cn.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days "$days" \
        -extfile "$cn.ext" -out "$cn.pem" 2>/dev/null
    rm -f "$cn.csr" "$cn.ext"
done
chmod 600 ./*.key
echo "certificates in $(pwd): ca.pem, tail-serve.{pem,key}, robot.{pem,key}"
