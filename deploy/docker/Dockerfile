# The Flotilla image: every service binary and the shared libraries they link, on an
# empty base. Nothing is pulled: `scripts/build-images.sh` stages `rootfs/` (binaries
# from `cargo build --release`, libraries found with `ldd`) beside this file and builds.
FROM scratch
COPY rootfs/ /
ENV PATH=/usr/local/bin \
    RUST_LOG=info,zenoh=warn \
    FLOTILLA_RECORD_DIR=/recordings
WORKDIR /recordings
# Zenoh: every peer listens here; the plant's port is published to the host.
EXPOSE 7447
CMD ["flotilla", "--help"]
