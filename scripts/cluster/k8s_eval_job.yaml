# A Kubernetes Indexed Job over a split's exported scenes: 8 shards (completions), 4 at a time.
#   kubectl apply -f scripts/cluster/k8s_eval_job.yaml
#   # when the Job has completed (all shards on the shared volume):
#   kubectl run merge --rm -it --image=<your uniworld image> -- scripts/cluster/merge.sh /data/results/navtest 8
# The image must hold the uniworld binary on PATH and this repository's scripts/ at /uniworld/scripts.
apiVersion: batch/v1
kind: Job
metadata:
  name: uniworld-eval
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 4
  backoffLimitPerIndex: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: eval
          image: your-registry/uniworld:latest
          command: ["/uniworld/scripts/cluster/eval_shard.sh"]
          env:
            - { name: SHARDS, value: "8" }
            - { name: SCENES, value: /data/scenes/navtest }
            - { name: RESULTS, value: /data/results/navtest }
            - { name: RAYON_NUM_THREADS, value: "16" }
          resources:
            requests: { cpu: "16", memory: 32Gi }
          volumeMounts:
            - { name: data, mountPath: /data }
      volumes:
        - name: data
          persistentVolumeClaim: { claimName: uniworld-data }
