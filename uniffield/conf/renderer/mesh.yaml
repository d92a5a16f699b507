# Ray-cast a mesh (or a backend's extracted mesh) with Open3D.
name: mesh
