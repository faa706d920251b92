# The paper's stream (§IV-B): intersection → circular → roundabout.
name: paper
order: [intersection, circular, roundabout]
