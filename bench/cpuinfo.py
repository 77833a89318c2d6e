"""The CPU a comparison ran on, printed beside its figures (figures from different CPUs are not
comparable): the model name, family/model, logical CPUs and the vector extensions that pvmap's
kernels and its peers' choose between. The same fields as `pvmap_core::cpu::CpuInfo`.
"""

import os
import platform

EXTENSIONS = ["sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512cd",
              "avx512dq", "avx512vl", "avx512_vnni", "avx512_bf16", "avx512_fp16"]


def describe():
    """One line: `cpu: MODEL (family/model F/M), N logical CPUs, ARCH with EXT ...`."""
    model, family, number, flags = None, None, None, set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key, value = key.strip(), value.strip()
                if key == "model name" and model is None:
                    model = value
                elif key == "cpu family" and family is None:
                    family = value
                elif key == "model" and number is None:
                    number = value
                elif key == "flags" and not flags:
                    flags = set(value.split())
    except OSError:
        pass
    model = model or platform.processor() or "unknown"
    fm = f" (family/model {family}/{number})" if family and number else ""
    # /proc/cpuinfo spells some flags with underscores where Rust's feature names have none.
    ext = [e.replace("_", "").replace("sse42", "sse4.2") for e in EXTENSIONS if e in flags]
    ext_text = " ".join(ext) if ext else "no vector extensions listed"
    return f"cpu: {model}{fm}, {os.cpu_count()} logical CPUs, {platform.machine()} with {ext_text}"


if __name__ == "__main__":
    print(describe())
