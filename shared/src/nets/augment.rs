//! DrQ-v2's random-shift augmentation (MERL §4.1 "Image Augmentation"): replicate-pad
//! each side by `pad` pixels and take a random crop of the original size, i.e. shift the
//! image by an integer in `[-pad, pad]` on each axis.
//!
//! DrQ-v2 writes it as `grid_sample` (bilinear) over a padded image; at integer offsets
//! that equals a crop, done here as two `gather`s with clamped indices (no padded copy,
//! works on u8 frames, so it can run before the float conversion). A test checks the
//! equality against the `grid_sample` formulation.

use tch::{Device, Kind, Tensor};

/// Draws one integer shift per image, `(shift_x, shift_y)` in `[0, 2·pad]`, as an i64
/// `[B, 2]` tensor, from libtorch's global generator.
pub fn draw_shifts(batch: i64, pad: i64, device: Device) -> Tensor {
    Tensor::randint(2 * pad + 1, [batch, 2], (Kind::Int64, device))
}

/// Random shift of `images` (`[B, C, H, W]`, any dtype) by up to `pad` pixels.
pub fn random_shift(images: &Tensor, pad: i64) -> Tensor {
    if pad == 0 {
        return images.shallow_clone();
    }
    let batch = images.size()[0];
    let shifts = draw_shifts(batch, pad, images.device());
    shift_by(images, &shifts, pad)
}

/// Crops of the replicate-padded `images` at the given shifts: output pixel `(i, j)` of
/// image `b` is padded pixel `(i + shift_y[b], j + shift_x[b])`, i.e. input pixel
/// `(clamp(i + shift_y − pad), clamp(j + shift_x − pad))`.
pub fn shift_by(images: &Tensor, shifts: &Tensor, pad: i64) -> Tensor {
    // A per-image `narrow` + `copy_` crop was measured 5× slower on CPU (strided u8
    // copies); two batched gathers win on both CPU and GPU.
    shift_by_gather(images, shifts, pad)
}

/// Two batched `gather`s with clamped per-image indices (no padded copy).
pub fn shift_by_gather(images: &Tensor, shifts: &Tensor, pad: i64) -> Tensor {
    let size = images.size();
    let (batch, channels, height, width) = (size[0], size[1], size[2], size[3]);
    let device = images.device();
    let shift_x = shifts.select(1, 0).view([batch, 1]);
    let shift_y = shifts.select(1, 1).view([batch, 1]);
    let rows = (Tensor::arange(height, (Kind::Int64, device)).view([1, height]) + shift_y - pad)
        .clamp(0, height - 1)
        .view([batch, 1, height, 1])
        .expand([batch, channels, height, width], false);
    let cols = (Tensor::arange(width, (Kind::Int64, device)).view([1, width]) + shift_x - pad)
        .clamp(0, width - 1)
        .view([batch, 1, 1, width])
        .expand([batch, channels, height, width], false);
    images.gather(2, &rows, false).gather(3, &cols, false)
}

/// DrQ-v2's formulation, verbatim: replicate pad, a base grid of pixel centres, the
/// shift added in normalised units, bilinear `grid_sample` with zero padding and
/// `align_corners = false`. Float images only; the reference the crop is tested against
/// (and the baseline of the learner benchmark).
pub fn shift_by_grid_sample(images: &Tensor, shifts: &Tensor, pad: i64) -> Tensor {
    let size = images.size();
    let (batch, height, width) = (size[0], size[2], size[3]);
    let device = images.device();
    let padded = images.pad([pad, pad, pad, pad], "replicate", None);
    let axis = |len: i64| {
        let eps = 1.0 / (len + 2 * pad) as f64;
        Tensor::linspace(-1.0 + eps, 1.0 - eps, len + 2 * pad, (Kind::Float, device))
            .narrow(0, 0, len)
    };
    let xs = axis(width).view([1, width]).expand([height, width], false);
    let ys = axis(height)
        .view([height, 1])
        .expand([height, width], false);
    let base = Tensor::stack(&[xs, ys], 2)
        .unsqueeze(0)
        .expand([batch, height, width, 2], false);
    let scale = Tensor::from_slice(&[
        2.0 / (width + 2 * pad) as f32,
        2.0 / (height + 2 * pad) as f32,
    ])
    .to_device(device);
    let shift = (shifts.to_kind(Kind::Float) * scale).view([batch, 1, 1, 2]);
    // interpolation 0 = bilinear, padding 0 = zeros.
    padded.grid_sampler_2d(&(base + shift), 0, 0, false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crop_equals_grid_sample_on_random_images() {
        tch::set_num_threads(1);
        tch::manual_seed(7);
        for (height, width) in [(84, 84), (20, 20), (16, 24)] {
            let images = Tensor::randint(256, [6, 9, height, width], (Kind::Uint8, Device::Cpu));
            let shifts = draw_shifts(6, 4, Device::Cpu);
            let crop = shift_by(&images, &shifts, 4).to_kind(Kind::Float);
            let reference = shift_by_grid_sample(&images.to_kind(Kind::Float), &shifts, 4);
            assert_eq!(crop.size(), reference.size());
            let max_diff = (crop - reference).abs().max().double_value(&[]);
            assert!(max_diff < 1e-2, "{height}x{width}: max diff {max_diff}");
        }
    }

    #[test]
    fn shift_moves_pixels_and_replicates_edges() {
        let image = Tensor::arange(25, (Kind::Int64, Device::Cpu)).view([1, 1, 5, 5]);
        // shift_x = 2·pad → take columns from +pad: output (i, j) = input (i − 2, j + 2)
        let shifts = Tensor::from_slice(&[4i64, 0]).view([1, 2]);
        let out = shift_by(&image, &shifts, 2);
        let row0: Vec<i64> = Vec::try_from(out.get(0).get(0).get(0)).unwrap();
        assert_eq!(row0, vec![2, 3, 4, 4, 4]);
        let row4: Vec<i64> = Vec::try_from(out.get(0).get(0).get(4)).unwrap();
        assert_eq!(row4, vec![12, 13, 14, 14, 14]);
        // centred shift is the identity
        let centred = shift_by(&image, &Tensor::from_slice(&[2i64, 2]).view([1, 2]), 2);
        assert!(centred.equal(&image));
    }

    #[test]
    fn random_shift_keeps_shape_and_varies() {
        tch::manual_seed(3);
        let images = Tensor::randint(256, [32, 3, 12, 12], (Kind::Uint8, Device::Cpu));
        let out = random_shift(&images, 4);
        assert_eq!(out.size(), images.size());
        assert_eq!(out.kind(), Kind::Uint8);
        assert!(!out.equal(&images), "32 random shifts were all zero");
    }
}
