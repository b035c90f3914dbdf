//! Borrowed image views with an explicit row stride, over raw little-endian bytes, so that a
//! view can sit directly on a shared-memory sample or a decoded message without a copy.
//!
//! Pixel types are newtypes: [`Rgb8`], [`DepthMm`] (u16 millimetres), [`DepthM`] (f32 metres),
//! [`Label`] (u8 class id). A depth of 0 (or 65535 mm, or NaN m) means "no measurement".
//! Class probabilities are planar f32 (class-major, what a network emits): [`ProbabilityView`].

use std::marker::PhantomData;

/// A pixel stored as a fixed number of little-endian bytes.
pub trait Pixel: Copy + std::fmt::Debug + 'static {
    /// Bytes per pixel.
    const BYTES: usize;
    /// The ROS `sensor_msgs/Image` encoding of this pixel type.
    const ENCODING: &'static str;
    /// Decodes one pixel from exactly `BYTES` bytes.
    fn read(bytes: &[u8]) -> Self;
    /// Encodes one pixel into exactly `BYTES` bytes.
    fn write(self, bytes: &mut [u8]);
}

/// 8-bit RGB.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Rgb8(pub [u8; 3]);
/// Depth in millimetres; 0 and 65535 are "no measurement".
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DepthMm(pub u16);
/// Depth in metres; 0, NaN and non-finite are "no measurement".
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DepthM(pub f32);
/// A class id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash, PartialOrd, Ord)]
pub struct Label(pub u8);

impl DepthMm {
    /// The depth in metres, `None` when there is no measurement.
    pub fn metres(self) -> Option<f32> {
        (self.0 != 0 && self.0 != u16::MAX).then(|| f32::from(self.0) / 1000.0)
    }
}

impl DepthM {
    /// The depth in metres, `None` when there is no measurement.
    pub fn metres(self) -> Option<f32> {
        (self.0.is_finite() && self.0 > 0.0).then_some(self.0)
    }
    /// To millimetres, rounding; `DepthMm(0)` where there is no measurement or it does not fit.
    pub fn to_mm(self) -> DepthMm {
        match self.metres() {
            Some(m) if m * 1e3 < f32::from(u16::MAX) - 0.5 => DepthMm((m * 1e3).round() as u16),
            _ => DepthMm(0),
        }
    }
}

impl Pixel for Rgb8 {
    const BYTES: usize = 3;
    const ENCODING: &'static str = "rgb8";
    fn read(b: &[u8]) -> Self {
        Rgb8([b[0], b[1], b[2]])
    }
    fn write(self, b: &mut [u8]) {
        b[..3].copy_from_slice(&self.0);
    }
}
impl Pixel for DepthMm {
    const BYTES: usize = 2;
    const ENCODING: &'static str = "16UC1";
    fn read(b: &[u8]) -> Self {
        DepthMm(u16::from_le_bytes([b[0], b[1]]))
    }
    fn write(self, b: &mut [u8]) {
        b[..2].copy_from_slice(&self.0.to_le_bytes());
    }
}
impl Pixel for DepthM {
    const BYTES: usize = 4;
    const ENCODING: &'static str = "32FC1";
    fn read(b: &[u8]) -> Self {
        DepthM(f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn write(self, b: &mut [u8]) {
        b[..4].copy_from_slice(&self.0.to_le_bytes());
    }
}
impl Pixel for Label {
    const BYTES: usize = 1;
    const ENCODING: &'static str = "mono8";
    fn read(b: &[u8]) -> Self {
        Label(b[0])
    }
    fn write(self, b: &mut [u8]) {
        b[0] = self.0;
    }
}

/// Why a buffer cannot be viewed as an image.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ImageError {
    /// Width or height is zero.
    #[error("image size {width}x{height} is empty")]
    Empty {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
    },
    /// The row stride is shorter than a row.
    #[error("row stride {stride_bytes} B is shorter than a row of {width} px x {bytes_per_pixel} B")]
    StrideTooShort {
        /// Stride in bytes.
        stride_bytes: usize,
        /// Width in pixels.
        width: u32,
        /// Bytes per pixel.
        bytes_per_pixel: usize,
    },
    /// The buffer is shorter than the image.
    #[error("buffer of {len} B is too short for {width}x{height} with stride {stride_bytes} B (needs {needed} B)")]
    BufferTooShort {
        /// Buffer length.
        len: usize,
        /// Bytes needed.
        needed: usize,
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// Stride in bytes.
        stride_bytes: usize,
    },
    /// The message's encoding is not the one expected.
    #[error("image encoding `{found}` where `{expected}` was expected")]
    Encoding {
        /// Expected encoding.
        expected: &'static str,
        /// Encoding found.
        found: String,
    },
    /// Two images that must match in size do not.
    #[error("image size {found_w}x{found_h} does not match {expected_w}x{expected_h}")]
    SizeMismatch {
        /// Expected width.
        expected_w: u32,
        /// Expected height.
        expected_h: u32,
        /// Width found.
        found_w: u32,
        /// Height found.
        found_h: u32,
    },
}

fn check_layout(width: u32, height: u32, stride_bytes: usize, bpp: usize, len: usize) -> Result<(), ImageError> {
    if width == 0 || height == 0 {
        return Err(ImageError::Empty { width, height });
    }
    let row = width as usize * bpp;
    if stride_bytes < row {
        return Err(ImageError::StrideTooShort { stride_bytes, width, bytes_per_pixel: bpp });
    }
    let needed = stride_bytes * (height as usize - 1) + row;
    if len < needed {
        return Err(ImageError::BufferTooShort { len, needed, width, height, stride_bytes });
    }
    Ok(())
}

/// A borrowed, read-only image of pixels `P` over little-endian bytes, row-major with a stride.
#[derive(Debug, Clone, Copy)]
pub struct ImageView<'a, P: Pixel> {
    width: u32,
    height: u32,
    stride_bytes: usize,
    data: &'a [u8],
    _pixel: PhantomData<P>,
}

impl<'a, P: Pixel> ImageView<'a, P> {
    /// Views `data` as a `width`×`height` image whose rows start every `stride_bytes` bytes.
    pub fn new(width: u32, height: u32, stride_bytes: usize, data: &'a [u8]) -> Result<Self, ImageError> {
        check_layout(width, height, stride_bytes, P::BYTES, data.len())?;
        Ok(ImageView { width, height, stride_bytes, data, _pixel: PhantomData })
    }

    /// Views a tightly packed buffer.
    pub fn tight(width: u32, height: u32, data: &'a [u8]) -> Result<Self, ImageError> {
        Self::new(width, height, width as usize * P::BYTES, data)
    }

    /// Views a ROS `sensor_msgs/Image` payload after checking its encoding (and, for
    /// multi-byte pixels, that it is little-endian).
    pub fn from_ros(
        width: u32,
        height: u32,
        encoding: &str,
        is_bigendian: bool,
        step: u32,
        data: &'a [u8],
    ) -> Result<Self, ImageError> {
        let accepted = encoding == P::ENCODING
            || (P::ENCODING == "16UC1" && encoding == "mono16")
            || (P::ENCODING == "mono8" && encoding == "8UC1");
        if !accepted || (is_bigendian && P::BYTES > 1) {
            return Err(ImageError::Encoding { expected: P::ENCODING, found: encoding.to_owned() });
        }
        Self::new(width, height, step as usize, data)
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }
    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }
    /// Row stride in bytes.
    pub fn stride_bytes(&self) -> usize {
        self.stride_bytes
    }
    /// The bytes behind the view (from the first pixel to the end of the buffer).
    pub fn bytes(&self) -> &'a [u8] {
        self.data
    }

    /// The pixel at column `x`, row `y`; `None` outside the image.
    #[inline]
    pub fn get(&self, x: u32, y: u32) -> Option<P> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let o = y as usize * self.stride_bytes + x as usize * P::BYTES;
        self.data.get(o..o + P::BYTES).map(P::read)
    }

    /// The bytes of row `y` (exactly `width × BYTES` long); `None` outside the image.
    #[inline]
    pub fn row_bytes(&self, y: u32) -> Option<&'a [u8]> {
        if y >= self.height {
            return None;
        }
        let o = y as usize * self.stride_bytes;
        self.data.get(o..o + self.width as usize * P::BYTES)
    }

    /// The pixels of row `y`, left to right (empty outside the image).
    pub fn row(&self, y: u32) -> impl Iterator<Item = P> + 'a {
        self.row_bytes(y).unwrap_or(&[]).chunks_exact(P::BYTES).map(P::read)
    }

    /// Copies into a tightly packed owned buffer.
    pub fn to_tight_vec(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.width as usize * self.height as usize * P::BYTES);
        for y in 0..self.height {
            out.extend_from_slice(self.row_bytes(y).unwrap_or(&[]));
        }
        out
    }
}

impl ImageView<'_, DepthMm> {
    /// Converts u16 millimetres to tight f32 metres (no measurement → NaN), into `out`
    /// (resized as needed, so a reused buffer does not allocate).
    pub fn to_metres_into(&self, out: &mut Vec<f32>) {
        out.clear();
        for y in 0..self.height {
            out.extend(self.row(y).map(|d| d.metres().unwrap_or(f32::NAN)));
        }
    }
}

/// A borrowed, writable image of pixels `P`, row-major with a stride.
#[derive(Debug)]
pub struct ImageViewMut<'a, P: Pixel> {
    width: u32,
    height: u32,
    stride_bytes: usize,
    data: &'a mut [u8],
    _pixel: PhantomData<P>,
}

impl<'a, P: Pixel> ImageViewMut<'a, P> {
    /// Views `data` as a writable image.
    pub fn new(width: u32, height: u32, stride_bytes: usize, data: &'a mut [u8]) -> Result<Self, ImageError> {
        check_layout(width, height, stride_bytes, P::BYTES, data.len())?;
        Ok(ImageViewMut { width, height, stride_bytes, data, _pixel: PhantomData })
    }

    /// Writes the pixel at (`x`, `y`); `false` (and nothing written) outside the image.
    pub fn set(&mut self, x: u32, y: u32, p: P) -> bool {
        if x >= self.width || y >= self.height {
            return false;
        }
        let o = y as usize * self.stride_bytes + x as usize * P::BYTES;
        match self.data.get_mut(o..o + P::BYTES) {
            Some(b) => {
                p.write(b);
                true
            }
            None => false,
        }
    }

    /// A read-only view of the same pixels.
    pub fn as_view(&self) -> ImageView<'_, P> {
        ImageView {
            width: self.width,
            height: self.height,
            stride_bytes: self.stride_bytes,
            data: self.data,
            _pixel: PhantomData,
        }
    }
}

/// Per-pixel class probabilities, planar (class-major: all of class 0, then class 1, …), tight
/// rows, as a network's `C×H×W` softmax output.
#[derive(Debug, Clone, Copy)]
pub struct ProbabilityView<'a> {
    classes: usize,
    width: u32,
    height: u32,
    data: &'a [f32],
}

impl<'a> ProbabilityView<'a> {
    /// Views `data` (length `classes × width × height`).
    pub fn new(classes: usize, width: u32, height: u32, data: &'a [f32]) -> Result<Self, ImageError> {
        if width == 0 || height == 0 || classes == 0 {
            return Err(ImageError::Empty { width, height });
        }
        let needed = classes * width as usize * height as usize;
        if data.len() != needed {
            return Err(ImageError::BufferTooShort {
                len: data.len(),
                needed,
                width,
                height,
                stride_bytes: width as usize * 4,
            });
        }
        Ok(ProbabilityView { classes, width, height, data })
    }

    /// Number of classes.
    pub fn classes(&self) -> usize {
        self.classes
    }
    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }
    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }
    /// The planar data.
    pub fn data(&self) -> &'a [f32] {
        self.data
    }

    /// Probability of `class` at (`x`, `y`); `None` outside.
    #[inline]
    pub fn get(&self, class: usize, x: u32, y: u32) -> Option<f32> {
        if class >= self.classes || x >= self.width || y >= self.height {
            return None;
        }
        let plane = self.width as usize * self.height as usize;
        self.data.get(class * plane + y as usize * self.width as usize + x as usize).copied()
    }

    /// The most probable class at (`x`, `y`) and its probability (lowest id on ties); `None`
    /// outside the image.
    pub fn argmax(&self, x: u32, y: u32) -> Option<(Label, f32)> {
        let mut best: Option<(usize, f32)> = None;
        for c in 0..self.classes {
            let p = self.get(c, x, y)?;
            if best.is_none_or(|(_, bp)| p > bp) {
                best = Some((c, p));
            }
        }
        best.map(|(c, p)| (Label(u8::try_from(c).unwrap_or(u8::MAX)), p))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rgb_view_with_padding() {
        // 2×2 RGB with rows padded to 8 bytes.
        let data = [1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12];
        let v = ImageView::<Rgb8>::new(2, 2, 8, &data).unwrap();
        assert_eq!(v.get(1, 0), Some(Rgb8([4, 5, 6])));
        assert_eq!(v.get(0, 1), Some(Rgb8([7, 8, 9])));
        assert_eq!(v.get(2, 0), None);
        assert_eq!(v.row(1).collect::<Vec<_>>(), vec![Rgb8([7, 8, 9]), Rgb8([10, 11, 12])]);
        assert_eq!(v.to_tight_vec(), vec![1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]);
    }

    #[test]
    fn layout_errors() {
        assert!(matches!(ImageView::<Rgb8>::tight(0, 2, &[]), Err(ImageError::Empty { .. })));
        assert!(matches!(ImageView::<Rgb8>::new(2, 2, 5, &[0; 12]), Err(ImageError::StrideTooShort { .. })));
        assert!(matches!(
            ImageView::<DepthMm>::tight(2, 2, &[0; 7]),
            Err(ImageError::BufferTooShort { needed: 8, .. })
        ));
        assert!(matches!(
            ImageView::<DepthMm>::from_ros(1, 1, "rgb8", false, 2, &[0; 2]),
            Err(ImageError::Encoding { .. })
        ));
        assert!(ImageView::<DepthMm>::from_ros(1, 1, "16UC1", true, 2, &[0; 2]).is_err());
        assert!(ImageView::<DepthMm>::from_ros(1, 1, "mono16", false, 2, &[0; 2]).is_ok());
    }

    #[test]
    fn depth_conversions() {
        assert_eq!(DepthMm(1500).metres(), Some(1.5));
        assert_eq!(DepthMm(0).metres(), None);
        assert_eq!(DepthMm(u16::MAX).metres(), None);
        assert_eq!(DepthM(1.2345).to_mm(), DepthMm(1235));
        assert_eq!(DepthM(f32::NAN).to_mm(), DepthMm(0));
        assert_eq!(DepthM(-1.0).metres(), None);
        assert_eq!(DepthM(100.0).to_mm(), DepthMm(0));
        let bytes: Vec<u8> = [1000u16, 0, 2500, 65535].iter().flat_map(|d| d.to_le_bytes()).collect();
        let v = ImageView::<DepthMm>::tight(2, 2, &bytes).unwrap();
        let mut m = Vec::new();
        v.to_metres_into(&mut m);
        assert_eq!(m[0], 1.0);
        assert!(m[1].is_nan());
        assert_eq!(m[2], 2.5);
        assert!(m[3].is_nan());
        let f: Vec<u8> = [0.5f32, f32::NAN].iter().flat_map(|d| d.to_le_bytes()).collect();
        let vf = ImageView::<DepthM>::tight(2, 1, &f).unwrap();
        assert_eq!(vf.get(0, 0).and_then(DepthM::metres), Some(0.5));
        assert_eq!(vf.get(1, 0).and_then(DepthM::metres), None);
    }

    #[test]
    fn writable_labels() {
        let mut buf = vec![0u8; 6];
        let mut v = ImageViewMut::<Label>::new(3, 2, 3, &mut buf).unwrap();
        assert!(v.set(2, 1, Label(7)));
        assert!(!v.set(3, 0, Label(1)));
        assert_eq!(v.as_view().get(2, 1), Some(Label(7)));
        assert_eq!(buf[5], 7);
    }

    #[test]
    fn probabilities_argmax() {
        // 2 classes, 2×1 image: pixel 0 favours class 1, pixel 1 class 0.
        let data = [0.2, 0.9, 0.8, 0.1];
        let p = ProbabilityView::new(2, 2, 1, &data).unwrap();
        assert_eq!(p.argmax(0, 0), Some((Label(1), 0.8)));
        assert_eq!(p.argmax(1, 0), Some((Label(0), 0.9)));
        assert_eq!(p.get(2, 0, 0), None);
        assert!(ProbabilityView::new(2, 2, 1, &data[..3]).is_err());
        let tie = [0.5, 0.5];
        assert_eq!(ProbabilityView::new(2, 1, 1, &tie).unwrap().argmax(0, 0), Some((Label(0), 0.5)));
    }
}
