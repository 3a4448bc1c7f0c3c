#!/usr/bin/env bash
# deploy/cluster/slurm.sbatch — one mmrl run over a Slurm allocation: the first node is
# the hub (replay server, learner on its GPU, evaluator, mmrl-bridge hub), every other
# node an actor host (ACTORS_PER_HOST actors and mmrl-bridge host), linked by Zenoh over
# TLS over TCP with mutual authentication, with certificates made for this job.
#
# WRITTEN, NOT TESTED: no Slurm cluster was at hand. The roles it starts are tested on one
# machine between network namespaces (tests/tests/system/hosts.rs).
#
# Before: a checkout on a file system every node sees, set up and built once on a node
# like the compute nodes (`deploy/setup.sh && cargo build --release --workspace --bins`).
# Submit from the checkout: `sbatch --nodes=3 deploy/cluster/slurm.sbatch`.
#SBATCH --job-name=mmrl
#SBATCH --nodes=3
#SBATCH --ntasks-per-node=1
#SBATCH --exclusive
#SBATCH --time=24:00:00
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
config="${CONFIG:-deploy/configs/merl-reach-duplo.toml}"
actors_per_host="${ACTORS_PER_HOST:-14}"
port="${PORT:-7447}"
mapfile -t nodes < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
hub="${nodes[0]}"
hub_ip="$(getent ahostsv4 "$hub" | awk '{print $1; exit}')"
total=$(( (${#nodes[@]} - 1) * actors_per_host ))
certs="certs-$SLURM_JOB_ID"
names=(hub)
for i in $(seq 1 $(( ${#nodes[@]} - 1 ))); do names+=("h$i"); done
deploy/make-certs.sh "$certs" "${names[@]}"
tls() {  # the --set arguments of host $1's certificate
  printf '%s\n' --set "cluster.tls_ca=\"$certs/ca.pem\"" \
    --set "cluster.tls_cert=\"$certs/$1.pem\"" --set "cluster.tls_key=\"$certs/$1.key\""
}
mapfile -t hub_tls < <(tls hub)
srun --nodes=1 --ntasks=1 -w "$hub" deploy/run.sh "$config" --role hub --actors 0 \
  --set cluster.name="\"job-$SLURM_JOB_ID\"" --set cluster.actors_total="$total" \
  --set "cluster.listen=[\"tls/$hub_ip:$port\"]" "${hub_tls[@]}" &
hub_pid=$!
for i in $(seq 1 $(( ${#nodes[@]} - 1 ))); do
  mapfile -t host_tls < <(tls "h$i")
  srun --nodes=1 --ntasks=1 -w "${nodes[$i]}" deploy/run.sh "$config" --role actors \
    --connect "tls/$hub_ip:$port" --actors "$actors_per_host" \
    --set cluster.name="\"job-$SLURM_JOB_ID\"" --set cluster.actors_total="$total" \
    --set cluster.first_actor=$(( (i - 1) * actors_per_host )) --set cluster.host="\"h$i\"" \
    "${host_tls[@]}" &
done
# The run ends with the hub's (its budget, or the learner done); every actor host's launcher
# then ends on the hub's shutdown.
wait "$hub_pid"
wait
