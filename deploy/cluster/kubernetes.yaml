# deploy/cluster/kubernetes.yaml — one mmrl run on Kubernetes: a hub pod (replay server,
# learner on a GPU, evaluator, mmrl-bridge hub) behind a Service, and a StatefulSet of actor
# hosts (ACTORS_PER_HOST actors and mmrl-bridge host each; pod ordinal k runs actor indices
# k*ACTORS_PER_HOST ...), linked by Zenoh over TLS over TCP with mutual authentication.
#
# WRITTEN, NOT TESTED: no Kubernetes cluster was at hand. The roles it starts are tested on
# one machine between network namespaces (tests/tests/system/hosts.rs).
#
# Before: an image with the checkout at /mmrl, set up and built in it
# (`deploy/setup.sh && cargo build --release --workspace --bins`), pushed as IMAGE below;
# and the certificates as a Secret: `deploy/make-certs.sh certs hub mmrl-actors-0
# mmrl-actors-1 && kubectl create secret generic mmrl-certs --from-file=certs/`.
# Each pod mounts only the files it needs in a real deployment; this sample mounts all.
# An actor host's run ends when the hub's does, and a StatefulSet starts its pods again:
# delete it (`kubectl delete statefulset mmrl-actors`) once the hub's Job has completed.
apiVersion: v1
kind: Service
metadata:
  name: mmrl-hub
spec:
  selector: {app: mmrl-hub}
  ports: [{name: zenoh, port: 7447, targetPort: 7447, protocol: TCP}]   # tls/
---
apiVersion: batch/v1
kind: Job
metadata:
  name: mmrl-hub
spec:
  backoffLimit: 0
  template:
    metadata:
      labels: {app: mmrl-hub}
    spec:
      restartPolicy: Never
      containers:
        - name: hub
          image: IMAGE
          workingDir: /mmrl
          command: ["deploy/run.sh", "deploy/configs/merl-reach-duplo.toml", "--role", "hub",
                    "--actors", "0",
                    "--set", "cluster.actors_total=28",
                    "--set", "cluster.listen=[\"tls/0.0.0.0:7447\"]",
                    "--set", "cluster.tls_ca=\"/certs/ca.pem\"",
                    "--set", "cluster.tls_cert=\"/certs/hub.pem\"",
                    "--set", "cluster.tls_key=\"/certs/hub.key\"",
                    "--set", "run.dir=\"/runs\""]
          ports: [{containerPort: 7447, protocol: TCP}]
          resources:
            limits: {nvidia.com/gpu: 1, cpu: "16", memory: 64Gi}
          volumeMounts:
            - {name: certs, mountPath: /certs, readOnly: true}
            - {name: runs, mountPath: /runs}
            - {name: shm, mountPath: /dev/shm}
      volumes:
        - {name: certs, secret: {secretName: mmrl-certs}}
        - {name: runs, emptyDir: {}}
        - {name: shm, emptyDir: {medium: Memory}}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: mmrl-actors
spec:
  serviceName: mmrl-actors
  replicas: 2
  selector: {matchLabels: {app: mmrl-actors}}
  template:
    metadata:
      labels: {app: mmrl-actors}
    spec:
      containers:
        - name: actors
          image: IMAGE
          workingDir: /mmrl
          env:
            - {name: ACTORS_PER_HOST, value: "14"}
          command: ["bash", "-c"]
          args:
            - |
              set -eu
              k="${HOSTNAME##*-}"
              exec deploy/run.sh deploy/configs/merl-reach-duplo.toml --role actors \
                --connect tls/mmrl-hub:7447 --actors "$ACTORS_PER_HOST" \
                --set cluster.actors_total=28 \
                --set cluster.first_actor=$(( k * ACTORS_PER_HOST )) \
                --set cluster.host="\"$HOSTNAME\"" \
                --set cluster.tls_ca='"/certs/ca.pem"' \
                --set cluster.tls_cert="\"/certs/$HOSTNAME.pem\"" \
                --set cluster.tls_key="\"/certs/$HOSTNAME.key\"" \
                --set run.dir='"/runs"'
          resources:
            limits: {cpu: "16", memory: 32Gi}
          volumeMounts:
            - {name: certs, mountPath: /certs, readOnly: true}
            - {name: runs, mountPath: /runs}
            - {name: shm, mountPath: /dev/shm}
      volumes:
        - {name: certs, secret: {secretName: mmrl-certs}}
        - {name: runs, emptyDir: {}}
        - {name: shm, emptyDir: {medium: Memory}}
