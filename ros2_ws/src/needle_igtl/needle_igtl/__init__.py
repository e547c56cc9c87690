"""OpenIGTLink (PLUS Server, 3D Slicer) and video sources for the needle-steering graph."""
