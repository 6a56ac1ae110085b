"""
Figures of the package (matplotlib is optional and imported lazily, Agg backend).

* :func:`plot_arm_motion`: the arm drawn along the path at several feed positions with the
  obstacles, like the paper's Fig. 13;
* :func:`plot_paths`: planned paths in 3D with the obstacles, and d_obs of the path point
  against its x coordinate (x_end), like the paper's Fig. 10-12.
"""

from typing import Any, Optional, Sequence

import numpy as np


def _obstacle_shells(scene: Any, lo: np.ndarray, hi: np.ndarray, cells: int = 48) -> list:
    """
    Return [(name, points (M, 3))]: grid points in a thin shell around each obstacle.

    Isosurface-free: points of a regular grid over the box [lo, hi] whose distance to the
    obstacle lies in (0, one cell]. Uses the scene's ``obstacles`` (each with ``distance``)
    when present (walls are left out), else ``scene.distance`` as one body.
    """
    axes = [np.linspace(lo[i], hi[i], cells) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing='ij'), -1).reshape(-1, 3)
    cell = float(np.max((hi - lo) / (cells - 1)))
    bodies = [(getattr(ob, 'name', '') or f'obstacle {k}', ob.distance)
              for k, ob in enumerate(getattr(scene, 'obstacles', ()) or ())
              if hasattr(ob, 'distance')]
    if not bodies and hasattr(scene, 'distance'):
        bodies = [('obstacles', scene.distance)]
    shells = []
    for name, distance in bodies:
        d = np.asarray(distance(grid), dtype=float)
        mask = (d > 0) & (d <= cell)
        shells.append((name, grid[mask]))
    return shells


def plot_arm_motion(motion: Any, scene: Optional[Any] = None, path: Optional[Any] = None,
                    filename: str = 'arm_motion.png', count: int = 6,
                    title: Optional[str] = None, feeds: Optional[Sequence[float]] = None) -> str:
    """
    Draw the arm along the path at ``count`` feed positions (paper Fig. 13) to a file.

    Parameters
    ----------
    motion : mpemda_ros.follow.Motion
        The sampled motion whose arm poses are drawn.
    scene : object with ``obstacles`` and/or ``distance(points (M, 3))``, optional
        Obstacles are drawn as scattered points of a thin shell around each one.
    path : array_like, shape (K, 3), optional
        The planned path (drawn as a dashed line).
    filename : str
        Output image (format from the extension).
    count : int
        Number of arm poses, evenly spread over the feed range (first and last included).
    title : str, optional
        Axes title (default: the motion's max psi).
    feeds : sequence of float, optional
        Explicit feeds to draw instead of ``count`` evenly spread ones.

    Returns
    -------
    str
        The file written.

    """
    if count < 1:
        raise ValueError(f'count must be >= 1, got {count}')
    try:
        # Imported here for start-up time: matplotlib is optional and slow to import.
        import matplotlib
        matplotlib.use('Agg')
        import matplotlib.pyplot as plt
    except ImportError as exc:   # optional dependency
        raise RuntimeError('plotting needs matplotlib (pip install matplotlib)') from exc

    if feeds is None:
        wanted = np.linspace(motion.feeds[0], motion.feeds[-1], count)
    else:
        wanted = np.asarray(feeds, dtype=float)
    index = np.unique(np.searchsorted(motion.feeds, wanted).clip(0, len(motion.feeds) - 1))
    fig = plt.figure(figsize=(9, 6))
    ax = fig.add_subplot(projection='3d')
    pts = [motion.joints[index].reshape(-1, 3)]
    if path is not None:
        p = np.asarray(path, dtype=float)
        ax.plot(p[:, 0], p[:, 1], p[:, 2], 'k--', lw=1, label='path')
        pts.append(p)
    colours = plt.cm.viridis(np.linspace(0, 1, len(index)))
    for colour, k in zip(colours, index):
        j = motion.joints[k]
        ax.plot(j[:, 0], j[:, 1], j[:, 2], '-o', color=colour, lw=2.5, ms=3,
                label=f'feed {motion.feeds[k]:.2f}')
    allpts = np.vstack(pts)
    lo, hi = allpts.min(axis=0) - 2.5, allpts.max(axis=0) + 2.5
    if scene is not None:
        for name, shell in _obstacle_shells(scene, lo, hi):
            if len(shell):
                ax.scatter(shell[:, 0], shell[:, 1], shell[:, 2], s=1, alpha=0.25)
                pts.append(shell)
    allpts = np.vstack(pts)
    ax.set_xlabel('X')
    ax.set_ylabel('Y')
    ax.set_zlabel('Z')
    lo, hi = allpts.min(axis=0) - 1.0, allpts.max(axis=0) + 1.0
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo)       # true proportions, as in Fig. 13
    ax.set_title(title or f'max psi {motion.max_psi_deg:.2f} deg')
    ax.legend(fontsize=7, loc='upper left')
    fig.savefig(filename, dpi=120)
    plt.close(fig)
    return filename


def path_distance_profile(scene: Any, path: Any, spacing: float = 0.05):
    """
    Return (x (S,), d_obs (S,)) sampled along a path every ``spacing`` (Fig. 12).

    Parameters
    ----------
    scene : object with ``distance(points (M, 3)) -> (M,)``
        The obstacles.
    path : array_like, shape (K, 3)
        The polyline.
    spacing : float
        Arc-length spacing of the samples.

    """
    path = np.asarray(path, dtype=float)
    pieces = []
    for a, b in zip(path[:-1], path[1:]):
        count = max(int(np.ceil(np.linalg.norm(b - a) / spacing)), 1)
        t = np.arange(count)[:, None] / count
        pieces.append(a + t * (b - a))
    pieces.append(path[-1:])
    samples = np.vstack(pieces)
    return samples[:, 0], np.asarray(scene.distance(samples), dtype=float)


def plot_paths(scene: Any, results: Sequence[Any], filename: str = 'paths.png',
               title: Optional[str] = None, clearance: float = 0.6) -> str:
    """
    Draw planned paths in 3D and their d_obs against x_end (paper Fig. 10-12) to a file.

    Parameters
    ----------
    scene : Scene
        Obstacles (drawn as point shells) and walls (left out).
    results : sequence of PlanResult
        Each with ``path`` (K, 3), ``variant``, ``n`` and ``metrics`` (may be None).
    filename : str
        Output image (PNG by extension).
    title : str, optional
        Figure title.
    clearance : float
        Drawn as a horizontal line in the d_obs plot.

    Returns
    -------
    str
        ``filename``.

    """
    # Imported here for start-up time: matplotlib is optional and slow to import.
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    drawn = [r for r in results if r is not None and len(getattr(r, 'path', ())) >= 2]
    fig = plt.figure(figsize=(13, 5.5))
    ax3 = fig.add_subplot(1, 2, 1, projection='3d')
    ax2 = fig.add_subplot(1, 2, 2)
    points = np.vstack([np.asarray(r.path, float) for r in drawn]) if drawn else \
        np.zeros((1, 3))
    lo = np.minimum(points.min(axis=0), [0.0, -4.0, -3.0]) - 0.5
    hi = np.maximum(points.max(axis=0), [21.0, 6.0, 4.0]) + 0.5
    for name, shell in _obstacle_shells(scene, lo, hi, cells=56):
        if len(shell):
            ax3.scatter(shell[:, 0], shell[:, 1], shell[:, 2], s=2, color='0.55', alpha=0.25,
                        depthshade=False)
    colours = plt.rcParams['axes.prop_cycle'].by_key()['color']
    for index, result in enumerate(drawn):
        path = np.asarray(result.path, float)
        label = result.variant + ('' if result.n is None else ' n=%.1f' % result.n)
        m = result.metrics
        if m is not None and np.isfinite(m.J100):
            label += ' (J x 100 = %.2f%s)' % (m.J100, '' if m.feasible else ', infeasible')
        colour = colours[index % len(colours)]
        ax3.plot(path[:, 0], path[:, 1], path[:, 2], '-', color=colour, lw=1.5, label=label)
        x, d = path_distance_profile(scene, path)
        ax2.plot(x, d, '-', color=colour, lw=1.2, label=label)
    ax3.set_xlabel('x')
    ax3.set_ylabel('y')
    ax3.set_zlabel('z')
    ax3.set_box_aspect(tuple(hi - lo))
    ax3.view_init(elev=28, azim=-58)
    ax2.axhline(clearance, color='k', ls='--', lw=0.8, label='clearance %.2f' % clearance)
    ax2.set_xlabel('x_end')
    ax2.set_ylabel('d_obs')
    ax2.set_ylim(0.0, 3.0)
    ax2.set_xlim(7.0, max(float(hi[0]) - 0.5, 8.0))
    ax2.legend(fontsize=7, loc='upper right')
    ax2.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(filename, dpi=110)
    plt.close(fig)
    return filename
