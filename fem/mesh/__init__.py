"""The structured grid and its named selectors: element and node numbering, faces, edges, boxes."""
