"""Optional ahead-of-time build of the compiled kernels (everything else is in pyproject.toml).

By default the wheel is pure Python and carries the kernel sources (``torchsph/csrc``); they
are compiled on first use. With ``TORCHSPH_BUILD_EXT=1`` the install compiles them now, with
``torch.utils.cpp_extension``, into ``torchsph/_ext/`` and records what it built for which
torch in ``torchsph/_ext/build_info.json``; torchsph then loads those modules while that
torch version (and the instruction set and sources) match, and says why when they do not.

The extension is bound to the exact torch it is compiled against, so it must be compiled
against the torch that will run it: install torch first, then

    pip install torch ninja "setuptools>=70.1"
    TORCHSPH_BUILD_EXT=1 pip install --no-build-isolation .

(an isolated build environment would not see that torch). Further variables:

    TORCHSPH_BUILD_EXT_ISA   CPU instruction sets: auto (this CPU's, default), all, or a
                             comma-separated list of avx2, baseline
    TORCHSPH_BUILD_EXT_CUDA  auto (default: where torch has CUDA and nvcc is found), 1, 0;
                             TORCH_CUDA_ARCH_LIST picks the architectures
"""

import importlib.util
import os
import sys
from pathlib import Path

from setuptools import setup

ROOT = Path(__file__).resolve().parent
BUILD_ENV = "TORCHSPH_BUILD_EXT"
ISA_ENV = "TORCHSPH_BUILD_EXT_ISA"
CUDA_ENV = "TORCHSPH_BUILD_EXT_CUDA"
TRUE, FALSE = ("1", "true", "yes", "on"), ("", "0", "false", "no", "off")


def _flag(name: str, default: str, choices=TRUE + FALSE) -> str:
    value = os.environ.get(name, default).strip().lower()
    if value not in choices:
        sys.exit(f"error: {name} must be one of {sorted(set(choices) - {''})}, got {value!r}")
    return value


def _load_build_module():
    """torchsph/ops/build.py by path: the package's dependencies may not be installed yet."""
    spec = importlib.util.spec_from_file_location("_torchsph_build", ROOT / "torchsph" / "ops" / "build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _isas(build) -> list[str]:
    value = os.environ.get(ISA_ENV, "auto").strip().lower() or "auto"
    if value == "auto":
        return [build.native_isa()]
    if value == "all":
        return list(build.ISA_FLAGS)
    isas = [v.strip() for v in value.split(",") if v.strip()]
    bad = [v for v in isas if v not in build.ISA_FLAGS]
    if bad or not isas:
        choices = list(build.ISA_FLAGS)
        sys.exit(f"error: {ISA_ENV} must be auto, all or a comma-separated list of {choices}, got {value!r}")
    return isas


def _extensions():
    try:
        import torch
        from torch.utils import cpp_extension
    except ImportError:
        sys.exit(
            f"error: {BUILD_ENV}=1 compiles the kernels against the installed torch, and no torch is importable "
            "here. Install torch first, then run `pip install --no-build-isolation .` (build isolation hides the "
            f"installed torch), or unset {BUILD_ENV} to compile on first use instead."
        )
    build = _load_build_module()

    def rel(paths):  # setuptools wants source paths relative to setup.py
        return [str(Path(p).relative_to(ROOT)) for p in paths]

    include = [str(build.SOURCE_DIR)]  # absolute: ninja compiles from the build folder
    exts, modules = [], {}
    for isa in _isas(build):
        kind = build.cpu_kind(isa)
        exts.append(
            cpp_extension.CppExtension(
                f"torchsph._ext.{kind}",
                rel(build.CPU_SOURCES),
                include_dirs=include,
                # -g0: the interpreter's CFLAGS may carry -g (a 12 MB module instead of 0.5 MB; same code)
                extra_compile_args=build.cpu_cflags(isa) + ["-g0"],
                extra_link_args=build.cpu_ldflags(),
            )
        )
        modules[kind] = {"isa": isa, "source_hash": build.source_hash(build.CPU_SOURCES)}
    cuda = _flag(CUDA_ENV, "auto", TRUE + FALSE + ("auto",))
    has_cuda = torch.version.cuda is not None and cpp_extension.CUDA_HOME is not None
    if cuda in TRUE and not has_cuda:
        sys.exit(f"error: {CUDA_ENV}={cuda}, but this torch has no CUDA or no CUDA compiler was found (CUDA_HOME)")
    if cuda in TRUE or (cuda == "auto" and has_cuda):
        exts.append(
            cpp_extension.CUDAExtension(
                "torchsph._ext.cuda",
                rel(build.CUDA_SOURCES),
                include_dirs=include,
                extra_compile_args={"cxx": ["-O3", "-g0"], "nvcc": build.CUDA_CFLAGS},
            )
        )
        modules["cuda"] = {
            "source_hash": build.source_hash(build.CUDA_SOURCES),
            "arch_list": os.environ.get("TORCH_CUDA_ARCH_LIST"),
        }

    class BuildExtension(cpp_extension.BuildExtension):
        """Each extension in its own temporary folder (the ISAs compile the same sources with
        different flags), then the record of what was built for which torch."""

        def build_extension(self, ext):
            temp = self.build_temp
            self.build_temp = os.path.join(temp, ext.name)
            try:
                super().build_extension(ext)
            finally:
                self.build_temp = temp
            kind = ext.name.rsplit(".", 1)[1]
            modules[kind]["file"] = os.path.basename(self.get_ext_fullpath(ext.name))

        def run(self):
            super().run()
            out = Path(self.get_ext_fullpath(self.extensions[0].name)).parent
            record = build.build_record({k: v for k, v in modules.items() if "file" in v})
            import json

            (out / build.PREBUILT_RECORD).write_text(json.dumps(record, indent=2) + "\n")

        def get_outputs(self):  # the record is installed with the modules
            outputs = super().get_outputs()
            return outputs + [str(Path(outputs[0]).parent / build.PREBUILT_RECORD)] if outputs else outputs

    return exts, {"build_ext": BuildExtension}


if _flag(BUILD_ENV, "0") in TRUE:
    ext_modules, cmdclass = _extensions()
    setup(ext_modules=ext_modules, cmdclass=cmdclass)
else:
    setup()
