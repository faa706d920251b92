# The easiest scenario first, then the two interaction-heavy ones.
name: curve_first
order: [circular, intersection, roundabout]
