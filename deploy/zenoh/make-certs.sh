#!/usr/bin/env bash
# Make a CA, a learner (server) certificate and an actor (client) certificate for Zenoh TLS,
# plus a user/password dictionary, under DIR (default ./certs). Nothing here is committed: run it
# on the machine that keeps the CA key, and hand each host only what it needs:
#   learner host: ca.pem, learner-key.pem, learner.pem, users.txt
#   actor hosts:  ca.pem, actor-key.pem, actor.pem, and one user:password line
# Usage: deploy/zenoh/make-certs.sh [DIR] [learner names or IP addresses...]
#   (localhost and 127.0.0.1 always). DIR must not hold a CA already: making a new one would
#   break every certificate it signed (remove DIR first to start over). Keep DIR out of version
#   control and out of what is copied to other machines (.gitignore and deploy/ray/cluster.yaml
#   leave out certs/).
set -euo pipefail
dir=${1:-certs}
shift || true
if [ -e "$dir/ca-key.pem" ]; then
  echo "$dir already holds a CA (ca-key.pem): not overwritten; remove $dir to make a new one" >&2
  exit 1
fi
mkdir -p "$dir"
cd "$dir"
umask 077
san="DNS:localhost,IP:127.0.0.1"
for name in "$@"; do
  if [[ $name =~ ^[0-9]+(\.[0-9]+){3}$ || $name == *:* ]]; then san="$san,IP:$name"  # an address
  else san="$san,DNS:$name"; fi
done

openssl req -x509 -newkey rsa:3072 -nodes -days 825 -subj "/CN=mintrl-ca" \
  -keyout ca-key.pem -out ca.pem 2>/dev/null

make_cert() {  # name, subjectAltName, extendedKeyUsage
  openssl req -newkey rsa:2048 -nodes -subj "/CN=mintrl-$1" -keyout "$1-key.pem" -out "$1.csr" \
    2>/dev/null
  printf 'subjectAltName=%s\nextendedKeyUsage=%s\n' "$2" "$3" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days 825 \
    -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
make_cert learner "$san" serverAuth,clientAuth
make_cert actor "DNS:mintrl-actor" clientAuth,serverAuth

password() { openssl rand -hex 16; }
actor_pw=$(password)
evaluator_pw=$(password)
printf 'actor:%s\nevaluator:%s\n' "$actor_pw" "$evaluator_pw" > users.txt

here=$(pwd)
cat > learner.json <<JSON
{"dictionary_file": "$here/users.txt", "root_ca": "$here/ca.pem",
 "key": "$here/learner-key.pem", "cert": "$here/learner.pem", "mtls": true}
JSON
cat > actor.json <<JSON
{"user": "actor", "password": "$actor_pw", "root_ca": "$here/ca.pem",
 "key": "$here/actor-key.pem", "cert": "$here/actor.pem", "mtls": true}
JSON
cat > evaluator.json <<JSON
{"user": "evaluator", "password": "$evaluator_pw", "root_ca": "$here/ca.pem",
 "key": "$here/actor-key.pem", "cert": "$here/actor.pem", "mtls": true}
JSON
echo "wrote CA, certificates, users.txt and learner/actor/evaluator security files to $here"
echo "learner: --listen tls/0.0.0.0:7447 --security $here/learner.json"
echo "actors:  --connect tls/LEARNER_HOST:7447 --security $here/actor.json"
