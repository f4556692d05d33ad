"""`soma view`: the interactive web viewer of a predictions store (viser), and what it draws with.

`colors` maps canonical displacements to the diverging inward-blue / outward-red colours and the legend;
`glb` encodes a coloured triangle mesh as a binary glTF (what viser sends to the browser); `frames` reads
a predictions store (and its canonical store, and optionally a residuals store) one time chunk at a time;
`server` builds the viser scene and controls. Only `server` imports viser.
"""
