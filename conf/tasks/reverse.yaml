# The paper's scenarios in reverse order (task-order sensitivity).
name: reverse
order: [roundabout, circular, intersection]
