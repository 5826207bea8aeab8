# A mug with a handle: cup of revolution (4 cm outer radius, 4 mm wall and bottom, 9 cm tall, open
# top) unioned with a torus handle (2.8 cm major, 6 mm minor radius) on +x. Origin at the centre of
# the cup's height on its axis, z up. Written by the project with trimesh (manifold booleans).
name: mug
mesh: mug.obj
mass: 0.3
