"""Regenerates the third-party fixtures in this folder, read by tests/fixtures.rs:
legacy and XML files written by VTK 9 (pip package `vtk`) and PLY files written by
plyfile. Run: python3 generate.py

Four particles, in file order, with ids 2 0 3 1 (shuffled, as SPlisHSPlasH reorders
particles); readers that sort by id must return them as file order [1, 3, 0, 2].
"""
import os
OUT = os.path.dirname(os.path.abspath(__file__))
import vtk, numpy as np
from vtk.util.numpy_support import numpy_to_vtk as n2v
pos = np.array([[0.5, 1.0, -2.0], [3.0, 0.25, 1.5], [-1.0, -1.0, 4.0], [2.0, 2.0, 2.0]], dtype=np.float32)
vel = np.array([[1, 0, 0], [0, 2, 0], [0, 0, 3], [4, 5, 6]], dtype=np.float32)
rho = np.array([1000.0, 1001.5, 999.25, 1002.0], dtype=np.float32)
ids = np.array([2, 0, 3, 1], dtype=np.uint32)
ug = vtk.vtkUnstructuredGrid()
pts = vtk.vtkPoints(); pts.SetData(n2v(pos, deep=True)); ug.SetPoints(pts)
for i in range(4):
    ug.InsertNextCell(vtk.VTK_VERTEX, 1, [i])
for name, arr in [("velocity", vel), ("density", rho), ("id", ids)]:
    a = n2v(arr, deep=True); a.SetName(name); ug.GetPointData().AddArray(a)
w = vtk.vtkUnstructuredGridWriter(); w.SetInputData(ug); w.SetFileTypeToBinary(); w.SetFileName(OUT + "/vtk9_binary.vtk"); w.Write()
w = vtk.vtkUnstructuredGridWriter(); w.SetInputData(ug); w.SetFileTypeToASCII(); w.SetFileName(OUT + "/vtk9_ascii.vtk"); w.Write()
w = vtk.vtkUnstructuredGridWriter(); w.SetInputData(ug); w.SetFileTypeToBinary(); w.SetFileVersion(42); w.SetFileName(OUT + "/vtk42_binary.vtk"); w.Write()
x = vtk.vtkXMLUnstructuredGridWriter(); x.SetInputData(ug); x.SetDataModeToAppended(); x.EncodeAppendedDataOff(); x.SetCompressorTypeToNone(); x.SetHeaderTypeToUInt64(); x.SetFileName(OUT + "/vtk9_appended_raw.vtu"); x.Write()
x = vtk.vtkXMLUnstructuredGridWriter(); x.SetInputData(ug); x.SetDataModeToAscii(); x.SetFileName(OUT + "/vtk9_ascii.vtu"); x.Write()
x = vtk.vtkXMLUnstructuredGridWriter(); x.SetInputData(ug); x.SetDataModeToAppended(); x.EncodeAppendedDataOff(); x.SetCompressorTypeToNone(); x.SetHeaderTypeToUInt32(); x.SetFileName(OUT + "/vtk9_appended_raw32.vtu"); x.Write()
x = vtk.vtkXMLUnstructuredGridWriter(); x.SetInputData(ug); x.SetFileName(OUT + "/vtk9_default.vtu"); x.Write()
import plyfile
v = np.zeros(4, dtype=[("x","f4"),("y","f4"),("z","f4"),("nx","f8"),("vx","f4"),("vy","f4"),("vz","f4"),("red","u1"),("density","f8"),("viscosity","f4")])
v["x"], v["y"], v["z"] = pos[:,0], pos[:,1], pos[:,2]
v["vx"], v["vy"], v["vz"] = vel[:,0], vel[:,1], vel[:,2]
v["nx"] = 0.5; v["red"] = 200; v["density"] = rho; v["viscosity"] = 1e-6
fe = np.empty(2, dtype=[("vertex_indices", object)]); fe["vertex_indices"] = [np.array([0,1,2],dtype=np.int32), np.array([1,2,3,0],dtype=np.int32)]
for name, text, bo in [("plyfile_ascii.ply", True, "="), ("plyfile_be.ply", False, ">")]:
    el = plyfile.PlyElement.describe(v, "vertex")
    fl = plyfile.PlyElement.describe(fe, "face", val_types={"vertex_indices": "i4"}, len_types={"vertex_indices": "u1"})
    plyfile.PlyData([fl, el], text=text, byte_order=bo, comments=["made with plyfile"]).write(os.path.join(OUT, name))
