# One task: roundabout alone (the imitation ceiling's one-task behaviour cloning).
name: only_roundabout
order: [roundabout]
