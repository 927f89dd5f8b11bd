"""Render a :class:`~common.scenes.layout.Layout` with MuJoCo, headless.

Set ``MUJOCO_GL`` before the first import of mujoco: ``egl`` (Mesa's software EGL here, or the GPU's
EGL driver on a machine with one) or ``osmesa`` (pure software, needs libosmesa). We default to EGL.
"""

from __future__ import annotations

import dataclasses
import io
import os
from xml.sax.saxutils import quoteattr

import numpy as np

from common.scenes.layout import HEADING, Layout

os.environ.setdefault("MUJOCO_GL", "egl")

CAMERA_HEIGHT = 1.0  # metres: eye level of a small mobile robot
CAMERA_FOVY = 60.0  # degrees, vertical
WALL_HEIGHT = 2.6


def _c(values) -> str:
    return " ".join(f"{float(v):.4f}" for v in values)


def _materials(layout: Layout) -> list[str]:
    pal = layout.palette
    floor = pal["floor_colour"]
    darker = [c * 0.82 for c in floor]
    grout = [min(1.0, c * 1.25) for c in floor]
    if pal["floor"] == "tiles":
        floor_tex = (
            f'<texture name="floor" type="2d" builtin="checker" rgb1="{_c(floor)}" rgb2="{_c(darker)}" '
            f'mark="edge" markrgb="{_c(grout)}" width="256" height="256"/>'
        )
        floor_mat = '<material name="floor" texture="floor" texrepeat="1 1" texuniform="true" reflectance="0.1"/>'
    elif pal["floor"] == "wood":
        floor_tex = (
            f'<texture name="floor" type="2d" builtin="checker" rgb1="{_c(floor)}" rgb2="{_c(darker)}" '
            f'mark="edge" markrgb="{_c([c * 0.6 for c in floor])}" width="256" height="256"/>'
        )
        floor_mat = '<material name="floor" texture="floor" texrepeat="0.6 2.4" texuniform="true" reflectance="0.05"/>'
    else:
        floor_tex = (
            f'<texture name="floor" type="2d" builtin="flat" rgb1="{_c(floor)}" mark="random" random="0.25" '
            f'markrgb="{_c(darker)}" width="512" height="512"/>'
        )
        floor_mat = '<material name="floor" texture="floor" texrepeat="2 2" texuniform="true"/>'
    lines = [floor_tex, floor_mat]
    for k in range(len(pal["walls"])):
        # Each wall carries its own non-repeating texture stretched over the whole wall, so a bare
        # stretch of wall seen from 0.25 m still looks different from each grid cell in front of it.
        lines.append(f'<texture name="wall{k}" type="2d" file="wall{k}.png"/>')
        lines.append(f'<material name="wall{k}" texture="wall{k}" texrepeat="1 1" texuniform="false"/>')
    for k, (colours, pattern) in enumerate(zip(pal["pictures"], pal["picture_patterns"])):
        lines.append(
            f'<texture name="picture{k}" type="2d" builtin="{pattern}" rgb1="{_c(colours[:3])}" '
            f'rgb2="{_c(colours[3:])}" width="64" height="64"/>'
        )
        lines.append(f'<material name="picture{k}" texture="picture{k}" texrepeat="{1 + k % 3} {1 + k % 2}"/>')
    lines.append('<material name="ceiling" rgba="0.95 0.95 0.93 1"/>')
    return lines


@dataclasses.dataclass(frozen=True)
class SceneModel:
    """An MJCF model and the texture files it names (picklable, so render workers can build it)."""

    xml: str
    assets: dict[str, bytes]


def wall_textures(layout: Layout, texels_per_metre: int = 64) -> dict[str, bytes]:
    """PNG wallpapers: the wall colour modulated by smooth random blotches and faint vertical streaks."""
    from PIL import Image

    rng = np.random.default_rng(layout.palette["wall_texture_seed"])
    x0, x1, z0, z1 = layout.bounds
    lengths = (x1 - x0, x1 - x0, z1 - z0, z1 - z0)  # S, N, W, E walls
    textures = {}
    for k, (colour, length) in enumerate(zip(layout.palette["walls"], lengths)):
        width, height = int(length * texels_per_metre), int(WALL_HEIGHT * texels_per_metre)
        coarse = rng.normal(0.0, 1.0, size=(max(2, int(WALL_HEIGHT * 3)), max(2, int(length * 3))))
        blotches = np.asarray(
            Image.fromarray(coarse.astype(np.float32)).resize((width, height), Image.Resampling.BICUBIC)
        )
        streaks = np.asarray(
            Image.fromarray(rng.normal(0.0, 1.0, size=(1, max(2, int(length * 12)))).astype(np.float32)).resize(
                (width, height), Image.Resampling.BILINEAR
            )
        )
        shade = 1.0 + 0.09 * blotches + 0.03 * streaks + rng.normal(0.0, 0.015, size=(height, width))
        rgb = np.clip(np.asarray(colour)[None, None, :] * shade[..., None], 0.0, 1.0)
        buffer = io.BytesIO()
        Image.fromarray((rgb * 255).astype(np.uint8)).save(buffer, format="PNG")
        textures[f"wall{k}.png"] = buffer.getvalue()
    return textures


def scene_model(layout: Layout) -> SceneModel:
    """The MJCF model of a furnished room; a single fixed camera is moved to each state's pose."""
    x0, x1, z0, z1 = layout.bounds
    cx, cz = (x0 + x1) / 2, (z0 + z1) / 2
    hx, hz = (x1 - x0) / 2, (z1 - z0) / 2
    t = 0.05
    body = [
        f'<geom type="plane" pos="{cx} {cz} 0" size="{hx} {hz} 0.1" material="floor"/>',
        f'<geom type="box" pos="{cx} {cz} {WALL_HEIGHT + t}" size="{hx} {hz} {t}" material="ceiling"/>',
        f'<geom type="box" pos="{cx} {z0 - t} {WALL_HEIGHT / 2}" size="{hx + 2 * t} {t} {WALL_HEIGHT / 2}" '
        'material="wall0"/>',
        f'<geom type="box" pos="{cx} {z1 + t} {WALL_HEIGHT / 2}" size="{hx + 2 * t} {t} {WALL_HEIGHT / 2}" '
        'material="wall1"/>',
        f'<geom type="box" pos="{x0 - t} {cz} {WALL_HEIGHT / 2}" size="{t} {hz} {WALL_HEIGHT / 2}" material="wall2"/>',
        f'<geom type="box" pos="{x1 + t} {cz} {WALL_HEIGHT / 2}" size="{t} {hz} {WALL_HEIGHT / 2}" material="wall3"/>',
    ]
    glowing: dict[tuple, str] = {}  # emission is a material property in MJCF
    for piece in layout.furniture + layout.landmarks:
        for part in piece.parts:
            x, z, y = part.center
            hx_, hz_, hy_ = part.half_size
            size = {"box": (hx_, hz_, hy_), "cylinder": (hx_, hy_), "sphere": (hx_,)}[part.shape]
            material = part.material
            if part.emission and not material:
                material = glowing.setdefault((part.rgba, part.emission), f"glow{len(glowing)}")
            look = f'material="{material}"' if material else f'rgba="{_c(part.rgba)}"'
            body.append(
                f'<geom name={quoteattr(piece.kind + "_" + str(len(body)))} type="{part.shape}" '
                f'pos="{_c((x, z, y))}" size="{_c(size)}" {look}/>'
            )
    glow_materials = [
        f'<material name="{name}" rgba="{_c(rgba)}" emission="{emission}"/>'
        for (rgba, emission), name in glowing.items()
    ]
    lights = []
    for fx in (0.25, 0.75):
        for fz in (0.25, 0.75):
            lx, lz = x0 + fx * (x1 - x0), z0 + fz * (z1 - z0)
            lights.append(
                f'<light pos="{lx:.3f} {lz:.3f} {WALL_HEIGHT - 0.2}" dir="0 0 -1" directional="false" diffuse="0.5 '
                '0.48 0.45" specular="0.05 0.05 0.05" attenuation="1 0.05 0.02" castshadow="false"/>'
            )
    xml = "\n".join(
        [
            '<mujoco model="usfnav_room">',
            '<visual><headlight ambient="0.42 0.42 0.42" diffuse="0.15 0.15 0.15" specular="0 0 0"/><quality '
            'shadowsize="0"/><global offwidth="1280" offheight="1280"/></visual>',
            "<asset>",
            *_materials(layout),
            *glow_materials,
            "</asset>",
            "<worldbody>",
            *lights,
            *body,
            f'<camera name="robot" pos="{cx} {cz} {CAMERA_HEIGHT}" fovy="{CAMERA_FOVY}"/>',
            "</worldbody>",
            "</mujoco>",
        ]
    )
    return SceneModel(xml, wall_textures(layout))


def camera_frame(x: float, z: float, rotation: int, height: float = CAMERA_HEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """World position and orientation matrix of the robot camera for a (location, heading) state."""
    dx, dz = HEADING[int(rotation)]
    forward = np.array([dx, dz, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(forward, up)
    # MuJoCo cameras look along their -z axis with +y up; columns of xmat are the camera axes.
    return np.array([x, z, height]), np.stack([right, up, -forward], axis=1)


class SceneRenderer:
    """Renders first-person frames of one layout; keep one per process (EGL contexts are not fork-safe)."""

    def __init__(self, scene: SceneModel, height: int = 300, width: int = 400):
        import mujoco

        self.model = mujoco.MjModel.from_xml_string(scene.xml, scene.assets)
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self.renderer = mujoco.Renderer(self.model, height, width)
        self.camera = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "robot")

    def render(self, x: float, z: float, rotation: int, offset: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        pos, mat = camera_frame(x + offset[0], z + offset[1], rotation)
        self.data.cam_xpos[self.camera] = pos
        self.data.cam_xmat[self.camera] = mat.ravel()
        self.renderer.update_scene(self.data, camera=self.camera)
        return self.renderer.render().copy()

    def close(self) -> None:
        self.renderer.close()
