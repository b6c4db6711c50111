"""Multi-resolution normal integration: normals or slopes to height (SPEC sections 2, 5).

A normal map (H, W, 3) in the SPEC frame (+x right, +y up = towards row 0, +z towards the
camera) gives the slopes ``p = dz/dx = -nx/nz`` and ``q = dz/dy = -ny/nz``; with x and y in
micrometres (the pixel pitch) the height z comes out in micrometres, positive out of the skin.
Every solve is the discrete least-squares problem of Simchony et al. (1990) over the edges
between neighbouring pixels, DCT-diagonalised on a rectangle and solved by preconditioned
conjugate gradients under a mask. Maps larger than ``tile`` are solved in two levels, an exact
float64 coarse level of block means and fine windows blended over their overlaps, so memory
stays bounded whatever the map size. With intrinsics K the log depth of a perspective camera
is integrated instead (Queau et al. 2018, section 2.2). docs/integration.md has the method,
its accuracy and its measured figures.

Modules, in the order the data flows through them:

- ``checks``: argument checks (pitch, tile, dtype policy, mask, shapes).
- ``sources``: per-pixel height steps from normals or slopes, with the mask; value checks.
- ``perspective``: log-depth steps from normals and a pinhole K; the check of K.
- ``steps``: edge steps by the fourth-order rule or the trapezoid (the discretisation).
- ``solvers``: the DCT-II solve on a rectangle and the PCG solve on a mask.
- ``plan``: block size, overlap and window grid (public :func:`plan`).
- ``coarse``: the exact float64 coarse level of block means (one streamed pass, one solve).
- ``windows``: one fine window (residual solve, constants, low-frequency correction, ramps).
- ``parallel``: the thread pool, with bounded work in flight.
- ``driver``: the schedule (direct, or coarse then windows), streaming finished rows.
- ``arrays``: :func:`integrate_normals`, :func:`integrate_gradients` (in memory).
- ``files``: :func:`integrate_file` (EXR to EXR, bounded memory).

The public names are those of ``__all__``. ``coarse``, ``windows`` and ``driver`` look the
rectangle solve up on its module at call time (``solvers._solve_rect``), so that patching
``services.integrate.solvers._solve_rect`` (the dtype test does) reaches every rectangle solve;
no submodule imports this package.

References
----------
.. [1] R. T. Frankot and R. Chellappa, "A method for enforcing integrability in shape from
       shading algorithms", IEEE TPAMI 10(4), 1988.
.. [2] T. Simchony, R. Chellappa and M. Shao, "Direct analytical methods for solving Poisson
       equations in computer vision problems", IEEE TPAMI 12(5), 1990 (the DCT solve of the
       Neumann problem).
.. [3] Y. Queau, J.-D. Durou and J.-F. Aujol, "Normal integration: a survey", Journal of
       Mathematical Imaging and Vision 60, 2018 (least squares over a masked domain with
       natural boundary, sections 3-4; perspective log-depth, section 2.2).
"""

from __future__ import annotations

from services.integrate.arrays import integrate_gradients, integrate_normals
from services.integrate.files import integrate_file
from services.integrate.plan import plan

__all__ = ["integrate_file", "integrate_gradients", "integrate_normals", "plan"]
