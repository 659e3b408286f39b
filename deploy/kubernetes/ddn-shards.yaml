# Kubernetes Indexed Job: `ddn eval` split into 8 shards, one pod each, all writing into one
# run folder on a shared volume (ReadWriteMany), then a Job that merges the shards.
#
#   kubectl apply -f deploy/kubernetes/ddn-shards.yaml
#   kubectl wait --for=condition=complete job/ddn-eval-merge --timeout=3h
#
# (the merge Job waits until all 8 shards have written their done.json).
#
# Pod I runs `ddn eval ... --shard I/8` (the episodes whose index is I modulo 8) into
# /runs/paper/eval/ddn/shards/shard-I-of-8; a pod that fails is retried and resumes from its
# shard's records. `ddn merge` writes the records and table one unsharded run writes.
# The image is any image with the `ddn` binary (`cargo install ddn-cli`) and the text encoder
# (`ddn models fetch --dir /models`).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: ddn-runs
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 20Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: ddn-eval-shards
  labels:
    app: ddn
    stage: shards
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimitPerIndex: 3
  maxFailedIndexes: 0
  template:
    metadata:
      labels:
        app: ddn
    spec:
      restartPolicy: Never
      containers:
        - name: ddn
          image: ghcr.io/ddn-rs/ddn:0.1.0
          command: ["/bin/sh", "-c"]
          args:
            - >-
              ddn eval --agent ddn
              --checkpoint /runs/paper/policy/ddn --grounding /runs/paper/grounding
              --episodes 500 --seeds 3 --model /models/all-MiniLM-L6-v2
              --out /runs/paper/eval/ddn
              --shard "${JOB_COMPLETION_INDEX}/8"
          env:
            - name: RAYON_NUM_THREADS
              value: "2"
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 4Gi
          volumeMounts:
            - name: runs
              mountPath: /runs
      volumes:
        - name: runs
          persistentVolumeClaim:
            claimName: ddn-runs
---
apiVersion: batch/v1
kind: Job
metadata:
  name: ddn-eval-merge
  labels:
    app: ddn
    stage: merge
spec:
  backoffLimit: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: merge
          image: ghcr.io/ddn-rs/ddn:0.1.0
          # Waits for every shard's done.json, then merges (refuses while any is missing).
          command: ["/bin/sh", "-c"]
          args:
            - >-
              until [ "$(ls /runs/paper/eval/ddn/shards/*/done.json 2>/dev/null | wc -l)" -ge 8 ];
              do sleep 30; done;
              ddn merge /runs/paper/eval/ddn
          volumeMounts:
            - name: runs
              mountPath: /runs
      volumes:
        - name: runs
          persistentVolumeClaim:
            claimName: ddn-runs
