# One task: intersection alone (the imitation ceiling's one-task behaviour cloning).
name: only_intersection
order: [intersection]
