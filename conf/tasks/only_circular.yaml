# One task: circular alone (the imitation ceiling's one-task behaviour cloning).
name: only_circular
order: [circular]
